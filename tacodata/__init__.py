"""tacodata: curate LeRobot datasets for tactile policy post-training (the data side of TACO).

Importing the package is cheap: heavy libraries (torch, lerobot, mujoco, rerun) are imported
where they are used.
"""

__version__ = "0.1.0"

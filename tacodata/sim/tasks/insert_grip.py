"""``insert_grip``: ``insert_press`` with the peg grasped 34 mm below its top instead of 14 mm.
Why: ``insert_press``'s π₀ closes the gripper about 7 mm above the expert's height, and a grasp
14 mm below the top survives +5 mm but not +8 mm (benchmarks/RESULTS-policy.md, session 14,
section 5), so most of its failures were an imitation error in z that no touch can see. Grasped
34 mm down the expert's grasp survives +20 mm, and it still inserts: the fingertips stay above
the block at its highest (session 15). The insertion, with the block's height that only touch
reveals, is unchanged.
"""

from __future__ import annotations

from tacodata.sim.tasks.insert_press import InsertPress

GRIP_DEPTH = 0.034   # m below the peg's top


class InsertGrip(InsertPress):
    name = "insert_grip"
    instruction = "pick up the green peg low and insert it into the square hole in front of it, whatever its height"
    grasp_depth = GRIP_DEPTH
    grip_threshold = 0.5
    # The retry landmark (``sim:retry``): 2 cm above the hole, the expert's waypoint before its descent.
    # A correction from a jam or a miss past it goes back up over the true hole and descends again,
    # instead of pressing on from where the peg is. This is only used when the sim generator is asked
    # to retry, so insert_grip's data and corrections without it are unchanged.
    phases = {**InsertPress.phases, "above_hole": 5}
    retry = "above_hole"

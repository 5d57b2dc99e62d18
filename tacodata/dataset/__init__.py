"""The LeRobot v3.0 dataset layer: the only code in tacodata that knows file layouts.

    ds = tacodata.dataset.open("path/to/dataset")
    ds.column("observation.tactile")          # (N, 12) float32, no video decoded
    ds.frames(3)                              # episode 3 of the first camera, (L, H, W, 3)
    with_columns(ds, {"progress": p}, "out", stage="annotate")   # a new version
"""

from tacodata.dataset.core import Dataset, open
from tacodata.dataset.write import (
    Episode,
    append_episodes,
    concatenate,
    select_episodes,
    with_columns,
    with_files,
)

__all__ = ["Dataset", "Episode", "append_episodes", "concatenate", "open", "select_episodes", "with_columns",
           "with_files"]

"""The LeRobot v3.0 dataset layer: the only code in tacodata that knows file layouts.

    ds = tacodata.dataset.open("path/to/dataset")
    ds.column("observation.tactile")          # (N, 12) float32, no video decoded
    ds.frames(3)                              # episode 3 of the first camera, (L, H, W, 3)
    with_columns(ds, {"progress": p}, "out", stage="annotate")   # a new version

Everything else asks this package where things are: :func:`is_dataset`,
:func:`lineage_parent`, :meth:`Dataset.sidecar_path` / :func:`sidecar_path`,
:meth:`Dataset.video_file`, and writes atomically through :func:`staged_dir`, :func:`staged_path`,
:func:`staged_file` and :func:`atomic_write_text`.
"""

from tacodata.dataset.core import Dataset, open
from tacodata.dataset.layout import is_dataset, meta_rel, sidecar_path
from tacodata.dataset.lineage import lineage_parent
from tacodata.dataset.staging import (
    atomic_write_json,
    atomic_write_text,
    check_target,
    staged_dir,
    staged_file,
    staged_path,
)
from tacodata.dataset.write import (
    Episode,
    append_episodes,
    concatenate,
    select_episodes,
    with_columns,
    with_files,
)

__all__ = ["Dataset", "Episode", "append_episodes", "atomic_write_json", "atomic_write_text", "check_target",
           "concatenate", "is_dataset", "lineage_parent", "meta_rel", "open", "select_episodes", "sidecar_path",
           "staged_dir", "staged_file", "staged_path", "with_columns", "with_files"]

"""Labels in other trainers' conventions, so existing pipelines consume tacodata's output.

- ``rlinf``: ``meta/advantages_{tag}.parquet`` as RLinf's CFG-RL / RECAP pipeline reads it:
  ``episode_index``, ``frame_index``, ``advantage`` (bool), ``advantage_continuous`` (float; here
  the binary label as 0.0/1.0, since TACO's labels are binary), ``value_current`` (p̂ where the
  dataset has ``progress_pred``, else NaN) and ``dataset_name``.
- ``sarm``: ``sarm_progress.parquet`` at the dataset root as lerobot's RA-BC weighting reads it:
  ``index``, ``episode_index``, ``frame_index``, ``progress_sparse`` (the unsigned keyframe
  progress p̄ = |progress|, in [0, 1]; SARM has no failure negation) and ``progress_dense``
  (NaN: not computed).

Each export is a new version: the dataset hard-linked plus that one file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

import tacodata.dataset as td
from tacodata.errors import TacoError


def rlinf_table(ds, name: str) -> pa.Table:
    if "advantage" not in ds.features:
        raise TacoError(f"{ds.root}: no 'advantage' column (run `tacodata label` first)")
    y = ds.column("advantage").astype(bool)
    value = ds.column("progress_pred").astype(np.float64) if "progress_pred" in ds.features else np.full(len(y), np.nan)
    return pa.table({"episode_index": pa.array(ds.column("episode_index")),
                     "frame_index": pa.array(ds.column("frame_index")),
                     "advantage": pa.array(y), "advantage_continuous": pa.array(y.astype(np.float64)),
                     "value_current": pa.array(value), "dataset_name": pa.array([name] * len(y))})


def sarm_table(ds) -> pa.Table:
    if "progress" not in ds.features:
        raise TacoError(f"{ds.root}: no 'progress' column (run `tacodata annotate` first)")
    p = np.abs(ds.column("progress").astype(np.float32))
    return pa.table({"index": pa.array(ds.column("index")), "episode_index": pa.array(ds.column("episode_index")),
                     "frame_index": pa.array(ds.column("frame_index")), "progress_sparse": pa.array(p),
                     "progress_dense": pa.array(np.full(len(p), np.nan, np.float32))})


def export_labels(ds, fmt: str, out: Path, *, tag: str = "tacodata"):
    if fmt == "rlinf":
        if not tag or any(c in tag for c in "/\\. "):
            raise TacoError(f"--tag must be a plain name, got {tag!r}")
        files = {td.meta_rel(f"advantages_{tag}.parquet"): rlinf_table(ds, Path(ds.root).name)}
    elif fmt == "sarm":
        files = {"sarm_progress.parquet": sarm_table(ds)}
    else:
        raise TacoError(f"unknown label format {fmt!r}")
    return td.with_files(ds, files, out, stage=f"export-{fmt}", params={"format": fmt, "tag": tag})

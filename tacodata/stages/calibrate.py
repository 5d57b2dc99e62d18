"""calibrate: tactile plausibility bounds from valid real trajectories (paper §3.2, "task-specific
bounds calibrated on valid real trajectories").

Per channel of ``observation.tactile`` (left fx … right tz):

- value bounds [lo, hi]: the q and 1 − q quantiles of the channel's values, widened by
  ``margin`` × (hi − lo) on each side (and by at least ``floor`` N or N·m, so a channel that
  never moves does not reject sensor noise);
- change bound: the 1 − q quantile of |F[t+1] − F[t]| within episodes, times (1 + margin),
  and at least ``floor``.

Valid real trajectories are the successful episodes of the chosen sources (demos by default).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tacodata.errors import TacoError

CHANNELS = [f"{s}.{a}" for s in ("left", "right") for a in ("fx", "fy", "fz", "tx", "ty", "tz")]


def bounds_kernel(values: np.ndarray, episode_lengths: np.ndarray, *, quantile: float, margin: float,
                  floor: float) -> dict:
    """Bounds from (N, 12) tactile values of whole episodes (consecutive, of the given lengths)."""
    x = np.asarray(values, dtype=np.float64)
    lo = np.quantile(x, quantile, axis=0)
    hi = np.quantile(x, 1 - quantile, axis=0)
    pad = np.maximum(margin * (hi - lo), floor)
    starts = np.concatenate([[0], np.cumsum(episode_lengths)[:-1]])
    same_episode = np.ones(len(x) - 1, dtype=bool)
    same_episode[starts[1:] - 1] = False  # no difference across an episode boundary
    diffs = np.abs(np.diff(x, axis=0))[same_episode]
    change = np.quantile(diffs, 1 - quantile, axis=0) if len(diffs) else np.zeros(x.shape[1])
    change = np.maximum(change * (1 + margin), floor)
    return {"min": (lo - pad).tolist(), "max": (hi + pad).tolist(), "max_change": change.tolist()}


def calibrate(ds, *, sources: tuple[str, ...] = ("demo",), quantile: float = 0.001, margin: float = 0.25,
              floor: float = 0.05) -> dict:
    """The bounds document (schemas/bounds.schema.json) for a dataset."""
    ds.require("observation.tactile")
    if not 0 <= quantile < 0.5:
        raise TacoError(f"--quantile must be in [0, 0.5), got {quantile}")
    if margin < 0 or floor < 0:
        raise TacoError("--margin and --floor must be ≥ 0")
    side = ds.episodes_sidecar.to_pylist()
    chosen = [r["episode_index"] for r in side if r["source"] in sources and r["outcome"] == "success"]
    if not chosen:
        raise TacoError(f"{ds.root}: no successful episode with source {' or '.join(sources)} to calibrate on")
    tactile = ds.column("observation.tactile")
    if tactile.shape[1:] != (12,):
        raise TacoError(f"{ds.root}: observation.tactile must have 12 channels, has {tactile.shape[1:]}")
    x = np.concatenate([tactile[ds.episode_slice(e)] for e in chosen])
    if not np.isfinite(x).all():
        raise TacoError(f"{ds.root}: observation.tactile has non-finite values in the calibration episodes")
    lengths = ds.lengths[chosen]
    b = bounds_kernel(x, lengths, quantile=quantile, margin=margin, floor=floor)
    names = ds.features["observation.tactile"].get("names")
    return {"channels": names if isinstance(names, list) and len(names) == 12 else CHANNELS, **b,
            "source": {"dataset": str(Path(ds.root).resolve()), "lineage_id": (ds.lineage or {}).get("id"),
                       "episodes": len(chosen), "frames": int(lengths.sum()), "sources": list(sources)},
            "params": {"quantile": quantile, "margin": margin, "floor": floor}}


def load_bounds(path: Path) -> dict:
    from tacodata.dataset.layout import read_json
    from tacodata.schemas import validate

    doc = read_json(Path(path))
    validate(doc, "bounds", str(path))
    lo, hi = np.asarray(doc["min"]), np.asarray(doc["max"])
    if (lo > hi).any():
        i = int(np.argmax(lo > hi))
        raise TacoError(f"{path}: channel {doc['channels'][i]}: min {lo[i]} > max {hi[i]}")
    return doc

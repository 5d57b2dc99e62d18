"""anchor (Recognize): failure-adjacent states of failed rollouts (CONTRACT §4, paper §3.2).

On a progress column p̂ (``progress_pred`` by default), window Δ and threshold ε, an episode of
length L has the candidate set

    A = { t : t + Δ ≤ L − 1  and  p̂[t+Δ] − p̂[t] < ε }

(the condition t + Δ ≤ L − 1 masks terminal states). t* = min A is the estimated failure onset.
At most N anchors are kept: t* always, then the rest by farthest-point selection in time: each
next anchor is the member of A farthest from every anchor chosen so far (ties: the earliest),
so anchors spread over the stalls instead of crowding next to t*.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.dataset.sidecar import rows_to_table
from tacodata.errors import BadParameter, TacoError
from tacodata.stats import Skip, Stats


# ---- kernels ---------------------------------------------------------------------------------------
def candidate_set(progress: np.ndarray, window: int, eps: float) -> np.ndarray:
    """A for one episode, ascending frame indices (int64)."""
    p = np.asarray(progress, dtype=np.float64)
    if window < 1:
        raise TacoError(f"window must be at least 1 frame, got {window}")
    n = len(p) - window
    if n <= 0:
        return np.zeros(0, dtype=np.int64)
    gain = p[window:] - p[:n]
    return np.flatnonzero(gain < eps).astype(np.int64)


def select_anchors(candidates: np.ndarray, max_anchors: int) -> np.ndarray:
    """At most ``max_anchors`` members of A: t* = min A first, then farthest-point in time."""
    a = np.asarray(candidates, dtype=np.int64)
    if max_anchors < 1:
        raise TacoError(f"max-anchors must be at least 1, got {max_anchors}")
    if len(a) <= max_anchors:
        return a.copy()
    chosen = [int(a[0])]
    dist = np.abs(a - a[0]).astype(np.float64)
    for _ in range(max_anchors - 1):
        i = int(np.argmax(dist))  # argmax returns the first (earliest) of equal distances
        chosen.append(int(a[i]))
        dist = np.minimum(dist, np.abs(a - a[i]))
    return np.sort(np.array(chosen, dtype=np.int64))


# ---- stage -------------------------------------------------------------------------------------------
def anchor(src, *, out: Path, column: str = "progress_pred", window: int = 5, eps: float = 0.01,
           max_anchors: int = 10, progress=None):
    """A new version with ``meta/tacodata/anchors.parquet`` and, in the episodes sidecar, each
    episode's ``estimated_onset`` (t*, or −1). Only failed rollouts get anchors."""
    import pyarrow as pa

    if column not in src.features:
        hint = " (run `tacodata progress` first, or pass --column progress)" if column == "progress_pred" else ""
        raise TacoError(f"{src.root}: no column {column!r}{hint}")
    if window < 1:
        raise BadParameter("window", f"must be at least 1 frame, got {window}")
    if max_anchors < 1:
        raise BadParameter("max_anchors", f"must be at least 1, got {max_anchors}")
    if not np.isfinite(eps):
        raise BadParameter("eps", f"must be finite, got {eps}")
    p_all = src.column(column)
    if p_all.ndim != 1:
        raise TacoError(f"{src.root}: column {column!r} must hold one value per frame")
    side = src.require_sidecar("anchor").to_pylist()
    rows: dict[str, list] = {"episode_index": [], "frame_index": [], "progress_pred": [], "is_onset": []}
    episodes = [r["episode_index"] for r in side if r["source"] == "rollout" and r["outcome"] == "failure"]
    for r in side:
        r["estimated_onset"] = -1
    iterator = episodes if progress is None else progress(episodes)
    no_stall = 0
    for e in iterator:
        p = p_all[src.episode_slice(e)]
        if not np.isfinite(p).all():
            raise TacoError(f"{src.root}: episode {e}: {column} has a non-finite value at frame "
                            f"{int(np.argmax(~np.isfinite(p)))}")
        a = candidate_set(p, window, eps)
        if len(a) == 0:
            no_stall += 1
            continue
        kept = select_anchors(a, max_anchors)
        side[e]["estimated_onset"] = int(a[0])
        rows["episode_index"] += [e] * len(kept)
        rows["frame_index"] += kept.tolist()
        rows["progress_pred"] += p[kept].astype(np.float64).tolist()
        rows["is_onset"] += (kept == a[0]).tolist()
    n = len(rows["episode_index"])
    table = pa.table({
        "episode_index": pa.array(rows["episode_index"], pa.int64()),
        "frame_index": pa.array(rows["frame_index"], pa.int64()),
        "progress_pred": pa.array(rows["progress_pred"], pa.float64()),
        "is_onset": pa.array(rows["is_onset"], pa.bool_()),
        "window": pa.array([int(window)] * n, pa.int64()),
        "eps": pa.array([float(eps)] * n, pa.float64()),
        "column": pa.array([column] * n, pa.string()),
    })
    params = {"column": column, "window": int(window), "eps": float(eps), "max_anchors": int(max_anchors)}
    stats = Stats({"anchors": n, "failed rollouts with anchors": len(episodes) - no_stall},
                  {Skip.DEMO: sum(r["source"] == "demo" for r in side),
                   Skip.SUCCESSFUL: sum(r["source"] == "rollout" and r["outcome"] == "success" for r in side),
                   Skip.NO_STALL: no_stall})
    return td.with_columns(src, {}, out, stage="anchor", params=params,
                           sidecars={"anchors": table, "episodes": rows_to_table(side)}, stage_stats=stats)


def onsets(ds) -> dict[int, int]:
    """t* of each failed rollout from a dataset written by anchor (−1: empty candidate set)."""
    side = ds.episodes_sidecar
    if "estimated_onset" not in side.column_names or ds.sidecar("anchors") is None:
        raise TacoError(f"{ds.root}: no anchors (run `tacodata anchor` first)")
    return {int(e): int(t) for e, t in zip(side["episode_index"].to_pylist(), side["estimated_onset"].to_pylist(),
                                           strict=True)}

"""Feature statistics in lerobot's layout, computed exactly and vectorized over episodes.

lerobot keeps, per feature, ``min, max, mean, std, count, q01, q10, q50, q90, q99`` both per
episode (``stats/<feature>/<stat>`` columns of meta/episodes) and globally (meta/stats.json).
Where lerobot estimates quantiles from histograms, tacodata computes them exactly (linear
interpolation, numpy's default), so they equal ``np.quantile`` on the same frames. Standard
deviations are population ones (ddof=0), as in lerobot.
"""

from __future__ import annotations

import numpy as np

from tacodata.dataset.layout import QUANTILES, STAT_NAMES


def as_2d(values: np.ndarray) -> np.ndarray:
    """(N,) → (N, 1); (N, D) unchanged, as float64."""
    arr = np.asarray(values, dtype=np.float64)
    return arr.reshape(len(arr), -1)


def segment_stats(values: np.ndarray, lengths: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of consecutive segments of ``values`` (one per episode, of the given lengths).

    Returns each stat as an array of shape (E, D) (``count`` as (E, 1)); no Python loop over
    rows or episodes.
    """
    x = as_2d(values)
    lengths = np.asarray(lengths, dtype=np.int64)
    if (lengths <= 0).any():
        raise ValueError("every episode needs at least one frame")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    n = lengths[:, None].astype(np.float64)
    mean = np.add.reduceat(x, starts, axis=0) / n
    seg = np.repeat(np.arange(len(lengths)), lengths)
    var = np.add.reduceat((x - mean[seg]) ** 2, starts, axis=0) / n
    out = {
        "min": np.minimum.reduceat(x, starts, axis=0),
        "max": np.maximum.reduceat(x, starts, axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": lengths[:, None].copy(),
    }
    # Exact per-segment quantiles: sort within segments once, then interpolate at positions.
    order = np.lexsort((x, np.broadcast_to(seg[:, None], x.shape)), axis=0)
    srt = np.take_along_axis(x, order, axis=0)
    for name, q in QUANTILES.items():
        pos = starts + q * (lengths - 1)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, starts + lengths - 1)
        frac = (pos - lo)[:, None]
        out[name] = srt[lo] * (1 - frac) + srt[hi] * frac
    return out


def global_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over all frames of a column (each stat of shape (D,), count (1,))."""
    x = as_2d(values)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    qs = np.quantile(x, list(QUANTILES.values()), axis=0)
    for i, name in enumerate(QUANTILES):
        out[name] = qs[i]
    return out


def aggregate(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Combine per-episode stats the way lerobot does (count-weighted; parallel variance).

    Used for video features, whose frames are not re-read to rebuild global stats. Quantiles
    are count-weighted means of the episodes' quantiles, as in lerobot 0.6.1.
    """
    counts = np.array([float(np.asarray(s["count"]).reshape(-1)[0]) for s in per_episode])
    w = counts / counts.sum()
    shape = np.asarray(per_episode[0]["mean"]).shape
    stack = {k: np.stack([np.asarray(s[k], dtype=np.float64).reshape(shape) for s in per_episode])
             for k in STAT_NAMES if k != "count"}
    wb = w.reshape((-1,) + (1,) * len(shape))
    mean = (stack["mean"] * wb).sum(axis=0)
    var = ((stack["std"] ** 2 + (stack["mean"] - mean) ** 2) * wb).sum(axis=0)
    out = {
        "min": stack["min"].min(axis=0),
        "max": stack["max"].max(axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": np.array([int(counts.sum())], dtype=np.int64),
    }
    for name in QUANTILES:
        out[name] = (stack[name] * wb).sum(axis=0)
    return out


def image_stats(frames: np.ndarray, max_samples: int = 100) -> dict[str, np.ndarray]:
    """Per-channel stats of (L, H, W, 3) uint8 frames scaled to [0, 1], shaped (3, 1, 1).

    Like lerobot, a subsample of frames (evenly spaced, at most ``max_samples``) and of pixels
    (every k-th, to about 150 px a side) is used; quantiles are exact on that sample.
    """
    n = len(frames)
    idx = np.unique(np.linspace(0, n - 1, min(n, max_samples)).round().astype(np.int64))
    h, w = frames.shape[1:3]
    step = max(1, int(max(h, w) // 150))
    sample = frames[idx, ::step, ::step, :].reshape(-1, frames.shape[-1])
    per_channel = [uint8_stats(sample[:, c]) for c in range(sample.shape[1])]
    out = {k: np.array([s[k] for s in per_channel]).reshape(-1, 1, 1) / 255 for k in per_channel[0]}
    out["count"] = np.array([n], dtype=np.int64)
    return out


def uint8_stats(values: np.ndarray) -> dict[str, float]:
    """Exact stats of uint8 values from their 256-bin histogram (equal to numpy's, in O(n))."""
    counts = np.bincount(values.reshape(-1), minlength=256).astype(np.int64)
    levels = np.arange(256, dtype=np.float64)
    n = int(counts.sum())
    mean = float((counts * levels).sum() / n)
    var = float((counts * (levels - mean) ** 2).sum() / n)
    nz = np.flatnonzero(counts)
    cum = np.cumsum(counts)
    out = {"min": float(nz[0]), "max": float(nz[-1]), "mean": mean, "std": var ** 0.5}
    for name, q in QUANTILES.items():
        pos = q * (n - 1)
        lo = int(np.floor(pos))
        v_lo = float(np.searchsorted(cum, lo, side="right"))      # the lo-th order statistic
        v_hi = float(np.searchsorted(cum, min(lo + 1, n - 1), side="right"))
        out[name] = v_lo + (pos - lo) * (v_hi - v_lo)
    return out


def to_json(stats: dict[str, np.ndarray]) -> dict[str, list]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}

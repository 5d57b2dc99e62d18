"""Resampling kernels: streams with sorted int64 ns times onto a fixed fps grid (numpy only).

Each picker returns the chosen sample index per grid time and its age (|grid − sample| in ns,
``inf`` where there is none); the caller drops frames whose age exceeds the stream's maximum.
"""

from __future__ import annotations

import numpy as np

NS = 1_000_000_000


def grid(t0: int, t1: int, fps: int) -> np.ndarray:
    """t0 + k/fps (ns, rounded) for every k with t_k ≤ t1 (1 µs tolerance for rounding)."""
    if t1 < t0:
        return np.zeros(0, np.int64)
    k = (int(t1) - int(t0) + 1000) * int(fps) // NS
    steps = np.arange(k + 1, dtype=np.int64)
    return int(t0) + (steps * NS + fps // 2) // fps


def sort_times(times: np.ndarray) -> tuple[np.ndarray, int]:
    """(stable order that sorts ``times``, number of steps backwards in the original order)."""
    times = np.asarray(times, np.int64)
    backwards = int(np.count_nonzero(np.diff(times) < 0))
    return np.argsort(times, kind="stable"), backwards


def pick_previous(ts: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The latest sample at or before each grid time (ties: the last such sample)."""
    idx = np.searchsorted(ts, g, side="right") - 1
    age = np.full(len(g), np.inf)
    ok = idx >= 0
    age[ok] = (g[ok] - ts[idx[ok]]).astype(np.float64)
    return np.maximum(idx, 0), age


def pick_nearest(ts: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sample closest in time to each grid time (ties: the earlier one)."""
    if len(ts) == 0:
        return np.zeros(len(g), np.int64), np.full(len(g), np.inf)
    right = np.clip(np.searchsorted(ts, g, side="left"), 0, len(ts) - 1)
    left = np.clip(right - 1, 0, len(ts) - 1)
    d_left = np.abs(g - ts[left]).astype(np.float64)
    d_right = np.abs(ts[right] - g).astype(np.float64)
    take_left = d_left <= d_right
    return np.where(take_left, left, right), np.where(take_left, d_left, d_right)


def window_mean(ts: np.ndarray, values: np.ndarray, g: np.ndarray, width_ns: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """(mean of the samples in [g − w/2, g + w/2] per grid time, number of samples there).

    Means of empty windows are NaN. A single-sample window returns that sample exactly.
    """
    values = np.asarray(values, np.float64).reshape(len(ts), -1)
    half = int(width_ns) // 2
    lo = np.searchsorted(ts, g - half, side="left")
    hi = np.searchsorted(ts, g + half, side="right")
    count = hi - lo
    csum = np.concatenate([np.zeros((1, values.shape[1])), np.cumsum(values, axis=0)])
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (csum[hi] - csum[lo]) / count[:, None]
    one = count == 1
    mean[one] = values[lo[one]]
    mean[count == 0] = np.nan
    return mean, count


def rate_hz(ts: np.ndarray) -> float:
    """Typical message rate: 1 / median interval (robust to pauses between episodes); 0 if unknown."""
    d = np.diff(np.asarray(ts, np.int64))
    d = d[d > 0]
    return float(NS / np.median(d)) if len(d) else 0.0


def frame_times(t0: int, n: int, fps: int) -> np.ndarray:
    """The first ``n`` grid times from ``t0`` (what ``grid`` produces; used by export)."""
    steps = np.arange(n, dtype=np.int64)
    return int(t0) + (steps * NS + fps // 2) // fps

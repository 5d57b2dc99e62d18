"""calibrate: tactile plausibility bounds from valid real trajectories (paper §3.2, "task-specific
bounds calibrated on valid real trajectories").

"Valid" means physically valid: every real recording is physics, whatever its task outcome. By
default the bounds are calibrated on all real episodes (demos and rollouts, failed ones
included), because the candidates start at anchors inside failed rollouts, whose contact states
(a jammed peg, a light press) the demos never show. ``failures="before-onset"`` cuts failed
rollouts at their onset, ``failures="exclude"`` drops them (the old demo-only behaviour with
``sources=("demo",)``); docs/filter.md has the measurements behind the default.

Per channel c of ``observation.tactile`` (left fx … right tz), from the robust quantile q:

- value bounds: [lo − margin·|lo| − floor, hi + margin·|hi| + floor] with lo, hi the q and 1 − q
  quantiles. The margin scales with the bound's own magnitude, not the range, so a channel that
  never changes sign (a pad's normal force only pushes) keeps its sign;
- ``max_change``: the 1 − q quantile of |F[t+1] − F[t]| within episodes × (1 + margin) + floor;
- ``cross_channel`` (version 3): a 12 × 12 linear model that predicts each channel's
  median-filter residual (F[t] − median(F[t−1], F[t], F[t+1])) from the other eleven channels'
  residuals, fitted by least squares on the real frames. A real contact transient moves the
  force and the torques of a pad together (the model explains it); a sensor spike or white noise
  moves one channel alone (the model does not). The *unexplained* residual is what the spike and
  noise checks read;
- ``max_spike``: the 1 − q quantile of the unexplained residual's magnitude × (1 +
  residual_margin) + floor/10, at least ``SPIKE_SHARE`` (a quarter) of the channel's range
  hi − lo (version 2: of one-frame excursions that come back, × (1 + margin) + floor);
- ``max_roughness`` (with ``noise_window``): per channel, the scale s_c (the 0.9 quantile of
  the channel's |unexplained residual|) × the noise bound. The statistic: over windows of
  ``noise_window`` (13) frames, the median over frames of the mean over channels of
  |unexplained residual| / s_c; the bound is ``NOISE_FACTOR`` (1.5) × its largest value on the
  real data's windows, so a candidate fails when its statistic over max_roughness exceeds 1.
  White noise raises every channel on every frame; a jam or a chattering eraser a few channels on
  a few frames (version 2: the largest median |second difference| over ``roughness_window``
  frames × (1 + margin) + floor/10, per channel);
- ``max_repeat``: the longest run of exactly repeated consecutive values in the real data (a
  frozen sensor repeats; a live one, even at rest, does not).

docs/filter.md has the measurements behind the version-3 statistics (detection of spikes and
noise against false rejects of MuJoCo-made segments).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tacodata.dataset.layout import read_json
from tacodata.errors import BadParameter, TacoError
from tacodata.schemas import validate

CHANNELS = [f"{s}.{a}" for s in ("left", "right") for a in ("fx", "fy", "fz", "tx", "ty", "tz")]
VERSION = 3
FAILURES = ("whole", "before-onset", "exclude")
ROUGHNESS_WINDOW = 9
# A one-frame excursion under this share of a channel's real range (its q … 1 − q quantiles) is not
# called a fault: MuJoCo's perturbed contacts (a slipping eraser) make unexplained dips that large
# on channels the calibration data explains well (docs/filter.md has the measurement).
SPIKE_SHARE = 0.25
# The margin of the spike and noise bounds (on the cross-channel residual), apart from the value
# bounds' ``margin``: the smallest of 1.5, 2.0, 2.5 that keeps MuJoCo-made candidates' false
# rejects at or under 5 % on both simulated tasks (docs/filter.md).
RESIDUAL_MARGIN = 2.0
# Version 3's noise statistic: over windows of NOISE_WINDOW frames, the median over frames of the
# mean over channels of |unexplained residual| / scale (scale: the channel's 0.9 quantile of it
# in the real data). White noise raises every channel on every frame; a jam or a chattering
# eraser raises a few channels on a few frames. The bound is NOISE_FACTOR × the largest value on
# the real data's own windows (docs/filter.md has the measurement).
NOISE_WINDOW = 13
NOISE_FACTOR = 1.5


def _episodes(x: np.ndarray, lengths: np.ndarray):
    start = 0
    for n in lengths:
        yield x[start:start + int(n)]
        start += int(n)


def spikes(x: np.ndarray) -> np.ndarray:
    """(T − 2, C): per interior frame, the size of a one-frame excursion that returns (else 0)."""
    if len(x) < 3:
        return np.zeros((0, x.shape[1]))
    a, b = x[1:-1] - x[:-2], x[1:-1] - x[2:]
    return np.where(a * b > 0, np.minimum(np.abs(a), np.abs(b)), 0.0)


def roughness(x: np.ndarray, window: int) -> np.ndarray:
    """(C,): the largest median |second difference| over the windows of ``window`` frames
    (the whole segment when it is shorter)."""
    d2 = np.abs(np.diff(x, n=2, axis=0))
    if len(d2) == 0:
        return np.zeros(x.shape[1])
    w = max(1, min(window - 2, len(d2)))
    from numpy.lib.stride_tricks import sliding_window_view

    return np.median(sliding_window_view(d2, w, axis=0), axis=-1).max(axis=0)


def median_residual(x: np.ndarray) -> np.ndarray:
    """(T − 2, C): each interior frame minus the median of it and its two neighbours (0 where
    the frame is between them): what a one-frame excursion adds to a smooth signal."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 3:
        return np.zeros((0, x.shape[1]))
    med = np.median(np.stack([x[:-2], x[1:-1], x[2:]]), axis=0)
    return x[1:-1] - med


def cross_channel_weights(residuals: np.ndarray) -> np.ndarray:
    """(C, C) W with a zero diagonal: column c predicts channel c's residual from the others'
    (ridge least squares; a tiny ridge keeps all-zero channels, a pad that never touches, finite)."""
    r = np.asarray(residuals, dtype=np.float64)
    n_c = r.shape[1]
    w = np.zeros((n_c, n_c))
    for c in range(n_c):
        o = [k for k in range(n_c) if k != c]
        a = r[:, o]
        g = a.T @ a
        ridge = 1e-6 * (np.trace(g) / len(o) + 1e-12)
        w[o, c] = np.linalg.solve(g + ridge * np.eye(len(o)), a.T @ r[:, c])
    return w


def unexplained(x: np.ndarray, weights) -> np.ndarray:
    """(T − 2, C): the median-filter residual minus what the other channels' residuals predict."""
    r = median_residual(x)
    return r - r @ np.asarray(weights, dtype=np.float64)


def noise_statistic(e: np.ndarray, scale, window: int) -> float:
    """Version 3's noise statistic of an unexplained residual (T − 2, C): the largest median,
    over windows of ``window`` frames, of the frame's mean over channels of |e| / scale. Row 0
    (frame 1, measured against the real anchor frame) is left out."""
    from numpy.lib.stride_tricks import sliding_window_view

    z = (np.abs(np.asarray(e, dtype=np.float64)) / np.asarray(scale, dtype=np.float64)).mean(axis=1)[1:]
    if len(z) == 0:
        return 0.0
    w = max(1, min(window - 3, len(z)))
    return float(np.median(sliding_window_view(z, w), axis=-1).max())


def window_median(e: np.ndarray, window: int) -> np.ndarray:
    """(C,): the largest median |e| over windows of ``window`` rows (all rows when fewer)."""
    from numpy.lib.stride_tricks import sliding_window_view

    e = np.abs(np.asarray(e, dtype=np.float64))
    if len(e) == 0:
        return np.zeros(e.shape[1])
    w = max(1, min(window - 2, len(e)))
    return np.median(sliding_window_view(e, w, axis=0), axis=-1).max(axis=0)


def repeat_run(x: np.ndarray) -> np.ndarray:
    """(C,): the longest run of frames whose value exactly equals the previous frame's."""
    same = np.diff(x, axis=0) == 0
    best = np.zeros(x.shape[1], dtype=int)
    run = np.zeros(x.shape[1], dtype=int)
    for row in same:
        run = np.where(row, run + 1, 0)
        best = np.maximum(best, run)
    return best


def bounds_kernel(values: np.ndarray, episode_lengths: np.ndarray, *, quantile: float, margin: float,
                  floor: float, window: int = ROUGHNESS_WINDOW, spike_share: float = SPIKE_SHARE,
                  residual_margin: float | None = None, noise_window: int = NOISE_WINDOW,
                  noise_factor: float = NOISE_FACTOR) -> dict:
    """Bounds (version 3 fields) from (N, 12) tactile values of whole episodes (consecutive, of the
    given lengths)."""
    x = np.asarray(values, dtype=np.float64)
    lengths = np.asarray(episode_lengths, dtype=int)
    rm = margin if residual_margin is None else residual_margin
    lo = np.quantile(x, quantile, axis=0)
    hi = np.quantile(x, 1 - quantile, axis=0)
    eps = list(_episodes(x, lengths))
    zero = np.zeros((0, x.shape[1]))
    diffs = np.concatenate([np.abs(np.diff(e, axis=0)) for e in eps if len(e) > 1] or [zero])
    change = np.quantile(diffs, 1 - quantile, axis=0) if len(diffs) else np.zeros(x.shape[1])
    per_episode = [median_residual(e) for e in eps]
    res = np.concatenate(per_episode or [zero])
    weights = cross_channel_weights(res) if len(res) else np.zeros((x.shape[1], x.shape[1]))
    unexp = [r - r @ weights for r in per_episode]
    flat = np.abs(np.concatenate(unexp or [zero]))
    spike = np.quantile(flat, 1 - quantile, axis=0) if len(flat) else np.zeros(x.shape[1])
    # + floor/100: a channel the real data never moves must not divide by zero
    scale = (np.quantile(flat, 0.9, axis=0) if len(flat) else np.zeros(x.shape[1])) + floor / 100 + 1e-9
    # noise_statistic slides its own window: over a whole episode it sees the same windows as over
    # every candidate-length slice of it
    noise = max([noise_statistic(u, scale, noise_window) for u in unexp if len(u) > 1] or [0.0])
    noise_bound = noise_factor * noise + 1e-9
    repeat = np.max([repeat_run(e) for e in eps if len(e) > 1] or [np.zeros(x.shape[1], int)], axis=0)
    return {"min": (lo - margin * np.abs(lo) - floor).tolist(), "max": (hi + margin * np.abs(hi) + floor).tolist(),
            "max_change": (change * (1 + margin) + floor).tolist(),
            "cross_channel": weights.tolist(),
            "max_spike": np.maximum(spike * (1 + rm) + floor / 10, spike_share * (hi - lo)).tolist(),
            # the noise bound per channel: scale × bound, so |e| / max_roughness averaged over the
            # channels has its windowed median ≤ 1 on real data
            "max_roughness": (scale * noise_bound).tolist(), "noise_window": int(noise_window),
            "roughness_window": int(window),
            "max_repeat": repeat.astype(int).tolist(),
            "quantiles": {"q": quantile, "lo": lo.tolist(), "hi": hi.tolist(), "change": change.tolist(),
                          "spike": spike.tolist(), "noise_scale": scale.tolist(), "noise": noise}}


def calibration_slices(ds, *, sources: tuple[str, ...], failures: str) -> list[tuple[int, int]]:
    """(episode, frames used) of the valid real episodes of ``sources``."""
    if failures not in FAILURES:
        raise BadParameter("failures", f"must be one of {', '.join(FAILURES)}, got {failures!r}")
    out = []
    for r in ds.episodes_sidecar.to_pylist():
        if r["source"] not in sources:
            continue
        n = int(ds.lengths[r["episode_index"]])
        if r["outcome"] != "success":
            onset = r.get("failure_onset")
            if failures == "exclude" or r["outcome"] != "failure":
                continue
            if failures == "before-onset":
                if onset is None or onset < 0:
                    continue
                n = min(n, int(onset))
        if n >= 1:
            out.append((int(r["episode_index"]), n))
    return out


def calibrate(ds, *, sources: tuple[str, ...] = ("demo", "rollout"), failures: str = "whole",
              quantile: float = 0.001, margin: float = 1.5, floor: float = 0.05,
              window: int = ROUGHNESS_WINDOW, spike_share: float = SPIKE_SHARE,
              residual_margin: float = RESIDUAL_MARGIN, noise_window: int = NOISE_WINDOW,
              noise_factor: float = NOISE_FACTOR, also: tuple = ()) -> dict:
    """The bounds document (schemas/bounds.schema.json, version 3) for a dataset, and for the
    datasets in ``also`` with it: more real recordings of the same task (the loop passes each
    iteration's policy rollouts, docs/run.md), whose episodes of ``sources`` count as ``ds``'s do.

    ``residual_margin`` widens the spike bounds and ``noise_factor`` (× the real data's largest
    noise statistic) sets the noise bound: the two checks on the cross-channel residual."""
    datasets = [ds, *also]
    for d in datasets:
        d.require("observation.tactile")
    if not 0 <= quantile < 0.5:
        raise BadParameter("quantile", f"must be in [0, 0.5), got {quantile}")
    for name, value in (("margin", margin), ("floor", floor), ("residual_margin", residual_margin)):
        if value < 0:
            raise BadParameter(name, f"must be ≥ 0, got {value}")
    if not (np.isfinite(noise_factor) and noise_factor > 0):
        raise BadParameter("noise_factor", f"must be > 0, got {noise_factor}")
    if window < 3:
        raise BadParameter("window", f"must be at least 3 frames, got {window}")
    if noise_window < 4:
        raise BadParameter("noise_window", f"must be at least 4 frames, got {noise_window}")
    if not 0 <= spike_share < 1:
        raise BadParameter("spike_share", f"must be in [0, 1), got {spike_share}")
    bad = [s for s in sources if s not in ("demo", "rollout")]
    if bad:
        raise BadParameter("sources", f"{bad[0]!r} is not real data (demo or rollout)")
    parts, lengths, by_kind = [], [], {}
    for d in datasets:
        chosen = calibration_slices(d, sources=tuple(sources), failures=failures)
        if not chosen:
            continue
        tactile = d.column("observation.tactile")
        if tactile.shape[1:] != (12,):
            raise TacoError(f"{d.root}: observation.tactile must have 12 channels, has {tactile.shape[1:]}")
        x = np.concatenate([tactile[d.episode_slice(e)][:n] for e, n in chosen])
        if not np.isfinite(x).all():
            raise TacoError(f"{d.root}: observation.tactile has non-finite values in the calibration episodes")
        parts.append(x)
        lengths += [n for _, n in chosen]
        side = {r["episode_index"]: r for r in d.episodes_sidecar.to_pylist()}
        for e, _ in chosen:
            kind = f"{side[e]['source']} {side[e]['outcome']}"
            by_kind[kind] = by_kind.get(kind, 0) + 1
    if not parts:
        where = ds.root if not also else f"{ds.root} and {len(also)} more"
        raise TacoError(f"{where}: no {' or '.join(sources)} episode to calibrate on (failures: {failures})")
    x, lengths = np.concatenate(parts), np.array(lengths)
    b = bounds_kernel(x, lengths, quantile=quantile, margin=margin, floor=floor, window=window,
                      spike_share=spike_share, residual_margin=residual_margin, noise_window=noise_window,
                      noise_factor=noise_factor)
    names = ds.features["observation.tactile"].get("names")
    extra = {"also": [str(Path(d.root).resolve()) for d in also]} if also else {}
    return {"version": VERSION, "channels": names if isinstance(names, list) and len(names) == 12 else CHANNELS,
            **b,
            "source": {"dataset": str(Path(ds.root).resolve()), "lineage_id": (ds.lineage or {}).get("id"),
                       **extra, "episodes": len(lengths), "frames": int(lengths.sum()), "sources": list(sources),
                       "failures": failures, "by_kind": by_kind},
            "params": {"quantile": quantile, "margin": margin, "floor": floor, "window": window,
                       "spike_share": spike_share, "residual_margin": residual_margin,
                       "noise_window": noise_window, "noise_factor": noise_factor}}


def load_bounds(path: Path) -> dict:
    doc = read_json(Path(path))
    validate(doc, "bounds", str(path))
    if doc.get("version", 1) >= 3 and "cross_channel" not in doc and ("max_spike" in doc or "max_roughness" in doc):
        raise TacoError(f"{path}: a version-3 bounds document with max_spike or max_roughness needs cross_channel "
                        "(its spike and noise bounds are on the cross-channel residual); re-run tacodata calibrate")
    lo, hi = np.asarray(doc["min"]), np.asarray(doc["max"])
    if (lo > hi).any():
        i = int(np.argmax(lo > hi))
        raise TacoError(f"{path}: channel {doc['channels'][i]}: min {lo[i]} > max {hi[i]}")
    return doc

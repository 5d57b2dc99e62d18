"""label: binary advantage labels for CFG-RL (CONTRACT §4, paper §3.3 and Algorithm 1).

- demos and successful rollouts: y = 1 on every frame;
- failed rollouts: y = 1 for t < t*, y = 0 for t ≥ t*, with t* = min A from ``anchor``;
  y = 0 on every frame when A is empty; with ``onsets="annotated"`` (an annotated set), t* is
  the annotated failure onset; with ``before_onset=0`` (not the paper's rule, an option), y = 0
  on every frame of a failed rollout: the frames before t* are the approach that led to it;
- retained imagined corrections: y = 1 on every frame.

With ``corrections`` the output is the aggregated training set: the labelled input followed by
the retained corrections, ``source`` kept per episode; ``ratio`` N caps imagined frames at N ×
the real frames by dropping whole corrections, chosen by a seeded permutation.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.errors import BadParameter, TacoError
from tacodata.stats import Skip, Stats

# Columns tacodata derives per version; they are not carried into an aggregate unless every part has them.
DERIVED = ("progress", "progress_pred", "advantage", "action_pred")
# The policy's inputs and targets: corrections must carry them (with every camera).
CORE = ("observation.tactile", "observation.state", "action")


# ---- kernels ------------------------------------------------------------------------------------------
def advantage_labels(length: int, source: str, outcome: str, onset: int = -1, before_onset: int = 1) -> np.ndarray:
    """y for one episode (int64). ``onset`` is t* for a failed rollout, −1 when A is empty;
    ``before_onset`` is the label of a failed rollout's frames before t* (the paper's 1)."""
    if source == "imagined" or source == "demo" or outcome == "success":
        return np.ones(length, dtype=np.int64)
    if outcome == "failure":
        y = np.zeros(length, dtype=np.int64)
        if onset >= 0:
            y[:onset] = before_onset
        return y
    raise TacoError(f"an episode with outcome {outcome!r} cannot be labelled (annotate it first)")


def cap_corrections(lengths: np.ndarray, real_frames: int, ratio: float, seed: int) -> np.ndarray:
    """Indices (ascending) of whole corrections to keep so their frames are ≤ ratio × real_frames.

    A seeded permutation orders the corrections; each is taken if it still fits the budget.
    """
    budget = ratio * real_frames
    order = np.random.default_rng(seed).permutation(len(lengths))
    used, keep = 0, []
    for i in order:
        if used + lengths[i] <= budget:
            keep.append(int(i))
            used += int(lengths[i])
    return np.sort(np.array(keep, dtype=np.int64))


def parse_ratio(text: str | None) -> float | None:
    """``1:N`` → N (imagined frames per real frame)."""
    if text is None:
        return None
    try:
        a, b = text.split(":")
        real, imagined = float(a), float(b)
    except ValueError:
        raise BadParameter("ratio", f"must look like 1:N, got {text!r}") from None
    if real <= 0 or imagined < 0 or not np.isfinite(real + imagined):
        raise BadParameter("ratio", f"must look like 1:N with N ≥ 0, got {text!r}")
    return imagined / real


# ---- stage ------------------------------------------------------------------------------------------------
ONSETS = ("anchor", "annotated")


def labels_for(ds, onset_from: str = "anchor", before_onset: int = 1) -> np.ndarray:
    """The advantage column. t* of a failed rollout is the anchor stage's estimate (``anchor``),
    or the annotated ``failure_onset`` (``annotated``: an annotated set, Algorithm 1's
    teleoperated successes and failures, which no value model needs to localise)."""
    from tacodata.stages.anchor import onsets

    if onset_from not in ONSETS:
        raise BadParameter("onsets", f"must be one of {', '.join(ONSETS)}, got {onset_from!r}")
    if before_onset not in (0, 1):
        raise BadParameter("before_onset", f"must be 0 or 1, got {before_onset!r}")
    side = ds.require_sidecar("label").to_pylist()
    failed = [r for r in side if r["source"] == "rollout" and r["outcome"] == "failure"]
    if not failed:
        t_star = {}
    elif onset_from == "annotated":
        missing = [r["episode_index"] for r in failed if r["failure_onset"] < 0]
        if missing:
            raise TacoError(f"{ds.root}: failed episode {missing[0]} has no annotated failure_onset "
                            f"(annotate it, or label with the anchor stage's t*)")
        t_star = {r["episode_index"]: int(r["failure_onset"]) for r in failed}
    else:
        t_star = onsets(ds)
    y = np.empty(ds.num_frames, dtype=np.int64)
    for r in side:
        e = r["episode_index"]
        if r["source"] == "rollout" and r["outcome"] == "unknown":
            raise TacoError(f"{ds.root}: episode {e} is a rollout with outcome 'unknown'; annotate it first")
        y[ds.episode_slice(e)] = advantage_labels(int(ds.lengths[e]), r["source"], r["outcome"], t_star.get(e, -1),
                                                  before_onset)
    return y


def label(src, *, out: Path, corrections=None, ratio: float | None = None, seed: int = 0,
          onsets: str = "anchor", before_onset: int = 1):
    """A new version with the ``advantage`` column; with ``corrections``, the aggregated set."""
    y = labels_for(src, onsets, before_onset)
    if corrections is None:
        if ratio is not None:
            raise BadParameter("ratio", "applies only with corrections (--corrections)")
        stats = Stats({"episodes": src.num_episodes, "frames": src.num_frames, "frames with y=1": int(y.sum())})
        return td.with_columns(src, {"advantage": y}, out, stage="label",
                               params={"onsets": onsets, "before_onset": before_onset},
                               stage_stats=stats)

    sources = set(corrections.episodes_sidecar["source"].to_pylist())
    if sources - {"imagined"}:
        raise TacoError(f"{corrections.root}: corrections must be imagined episodes, found {sorted(sources)}")
    core = [k for k in CORE if k in src.features] + src.camera_keys
    missing = [k for k in core if k not in corrections.features]
    if missing:
        raise TacoError(f"{corrections.root}: corrections lack feature(s) {', '.join(missing)} of {src.root}")
    # Other features (derived columns, simulator state, ...) are carried only where both inputs have them.
    need = [k for k in src.features if k not in DERIVED and src.features[k]["dtype"] != "video"
            and k in corrections.features]
    keep = [k for k in need if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")]
    keep += [k for k in ("progress_pred",) if k in src.features and k in corrections.features]
    keep.append("advantage")
    dropped = [k for k in src.features if k not in keep and k not in need and k not in src.camera_keys]
    params = {"corrections": str(Path(corrections.root).resolve()), "ratio": ratio, "seed": seed,
              "before_onset": before_onset, "dropped_columns": dropped}
    chosen = np.arange(corrections.num_episodes)
    if ratio is not None:
        chosen = cap_corrections(corrections.lengths, src.num_frames, ratio, seed)
        params["kept_corrections"] = int(len(chosen))
    with tempfile.TemporaryDirectory(dir=Path(out).parent if Path(out).parent.exists() else None,
                                     prefix=f".{Path(out).name}.subset-") as tmp:
        parts = [(src, {"advantage": y})]
        if len(chosen) == corrections.num_episodes:
            corr = corrections
        elif len(chosen):
            corr = td.select_episodes(corrections, chosen.tolist(), Path(tmp) / "subset", stage="ratio")
        else:
            corr = None
        n_corr = corr.num_frames if corr is not None else 0
        if corr is not None:
            parts.append((corr, {"advantage": np.ones(n_corr, dtype=np.int64)}))
        stats = Stats({"episodes": src.num_episodes + len(chosen), "frames": src.num_frames + n_corr,
                       "frames with y=1": int(y.sum()) + n_corr, "corrections": len(chosen)},
                      {Skip.OVER_RATIO: corrections.num_episodes - len(chosen)})
        result = td.concatenate(parts, out, stage="label", keep=keep, params=params,
                                parents=[src, corrections], stage_stats=stats)
    return result

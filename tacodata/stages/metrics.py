"""The paper's IDVM metrics (Table 2, Appendix C) as numpy kernels on per-episode arrays.

- Action Loss: mean Smooth L1 (β = 1) between predicted and recorded actions.
- SA (success AUROC): every successful trajectory paired with every failed one; a pair scores 1
  when the success has the higher trajectory score, 0.5 on a tie, 0 otherwise; SA is the mean.
  The trajectory score is ``trajectory_score``: the mean predicted progress over the last
  ``tail`` frames (the final value, smoothed over a few frames: a failed episode's signed
  progress ends negative, a success's ends near 1).
- VOC: Spearman rank correlation between predicted progress and frame order, per successful
  episode, averaged over episodes. A constant prediction carries no order and scores 0.
- FPL: the fraction of failed episodes with an annotated onset whose detected onset
  t* = min A (``tacodata.stages.anchor.candidate_set``, window Δ and threshold ε) lies within
  ``tolerance`` frames of the annotated onset; an empty candidate set is a miss.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tacodata.errors import TacoError


def smooth_l1(pred: np.ndarray, target: np.ndarray, beta: float = 1.0) -> float:
    """Mean Smooth L1: 0.5·d²/β where |d| < β, |d| − 0.5·β elsewhere (torch's definition)."""
    d = np.abs(np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64))
    if d.size == 0:
        raise TacoError("action loss: no frames")
    return float(np.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta).mean())


def rankdata(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties get the average of the ranks they span (as scipy's 'average')."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    starts = np.flatnonzero(np.concatenate([[True], xs[1:] != xs[:-1]]))
    ends = np.concatenate([starts[1:], [len(x)]])
    avg = (starts + ends + 1) / 2.0  # mean of ranks start+1 .. end
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = np.repeat(avg, ends - starts)
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's ρ (Pearson correlation of average ranks); 0 when either side is constant."""
    x, y = np.asarray(x), np.asarray(y)
    if x.shape != y.shape or x.ndim != 1:
        raise TacoError(f"spearman: need two 1-D arrays of one length, got {x.shape} and {y.shape}")
    if len(x) < 2:
        return 0.0
    rx, ry = rankdata(x) - (len(x) + 1) / 2.0, rankdata(y) - (len(y) + 1) / 2.0
    den = np.sqrt((rx * rx).sum() * (ry * ry).sum())
    return 0.0 if den == 0 else float((rx * ry).sum() / den)


def voc(progress_per_episode: Sequence[np.ndarray]) -> float:
    """Mean over (successful) episodes of ρ(p̂, frame order)."""
    if not progress_per_episode:
        raise TacoError("VOC: no successful episode to evaluate")
    return float(np.mean([spearman(np.asarray(p), np.arange(len(p))) for p in progress_per_episode]))


def auroc(pos_scores: Sequence[float], neg_scores: Sequence[float]) -> float:
    """Pairwise AUROC: P(score⁺ > score⁻) + ½ P(tie)."""
    pos = np.asarray(pos_scores, dtype=np.float64).reshape(-1, 1)
    neg = np.asarray(neg_scores, dtype=np.float64).reshape(1, -1)
    if pos.size == 0 or neg.size == 0:
        raise TacoError(f"SA: needs successful and failed episodes (got {pos.size} and {neg.size})")
    return float(((pos > neg) + 0.5 * (pos == neg)).mean())


def trajectory_score(progress: np.ndarray, tail: int = 5) -> float:
    """The score SA ranks trajectories by: mean p̂ over the last ``tail`` frames."""
    p = np.asarray(progress, dtype=np.float64)
    if len(p) == 0:
        raise TacoError("trajectory score: empty episode")
    if tail < 1:
        raise TacoError(f"tail must be at least 1 frame, got {tail}")
    return float(p[-tail:].mean())


def detected_onset(progress: np.ndarray, window: int, eps: float) -> int:
    """t* = min A of the anchor rule, or −1 when A is empty."""
    from tacodata.stages.anchor import candidate_set

    a = candidate_set(progress, window, eps)
    return int(a[0]) if len(a) else -1


def fpl(progress_per_episode: Sequence[np.ndarray], onsets: Sequence[int], *, window: int, eps: float,
        tolerance: int) -> float:
    """Fraction of failed episodes whose t* is within ``tolerance`` frames of the annotated onset."""
    if len(progress_per_episode) != len(onsets):
        raise TacoError("FPL: one annotated onset per episode is needed")
    if not onsets:
        raise TacoError("FPL: no failed episode with an annotated onset to evaluate")
    if tolerance < 0:
        raise TacoError(f"FPL tolerance must be ≥ 0 frames, got {tolerance}")
    hits = []
    for p, onset in zip(progress_per_episode, onsets, strict=True):
        t = detected_onset(p, window, eps)
        hits.append(t >= 0 and abs(t - int(onset)) <= tolerance)
    return float(np.mean(hits))

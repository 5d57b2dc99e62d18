"""Evaluating a progress backend on an annotated dataset: the paper's Action Loss, SA, VOC, FPL.

Works for any ``ProgressModel`` (``idvm:CKPT``, ``oracle``, a plug-in); Action Loss only when
the backend predicts actions. Actions are compared in standardized units: each dimension divided
by the standard deviation of the recorded actions over the evaluated frames, so the loss does not
depend on whether a dimension is in metres, radians or a 0–1 gripper command.
"""

from __future__ import annotations

import numpy as np

from tacodata.errors import TacoError


def evaluate(ds, model, episodes: list[int] | None = None, *, window: int = 5, eps: float = 0.01,
             tolerance: int = 5, tail: int = 5, progress=None) -> dict:
    """Metrics over ``episodes`` (default: all) of an annotated dataset; a JSON-ready dict."""
    from tacodata.backends import EpisodeInput
    from tacodata.stages import metrics as m

    if "progress" not in ds.features:
        raise TacoError(f"{ds.root}: no column 'progress' (run `tacodata annotate` first)")
    if window < 1:
        raise TacoError(f"--window must be at least 1 frame, got {window}")
    if tolerance < 0:
        raise TacoError(f"--tolerance must be ≥ 0 frames, got {tolerance}")
    if tail < 1:
        raise TacoError(f"--tail must be at least 1 frame, got {tail}")
    side = ds.episodes_sidecar.to_pylist()
    episodes = list(range(ds.num_episodes)) if episodes is None else list(episodes)
    bad = [e for e in episodes if not 0 <= e < ds.num_episodes]
    if bad:
        raise TacoError(f"{ds.root}: episode {bad[0]} does not exist ({ds.num_episodes} episodes)")
    preds: dict[int, np.ndarray] = {}
    act_pred, act_true = [], []
    target = ds.column("progress")
    iterator = episodes if progress is None else progress(episodes)
    for e in iterator:
        a, p = model.predict(EpisodeInput(ds, e))
        p = np.asarray(p, dtype=np.float64).reshape(-1)
        if len(p) != ds.lengths[e]:
            raise TacoError(f"backend {model.name}: {len(p)} predictions for episode {e} of {ds.lengths[e]} frames")
        preds[e] = p
        if a is not None and "action" in ds.features:
            act_pred.append(np.asarray(a, dtype=np.float64))
            act_true.append(ds.column("action")[ds.episode_slice(e)].astype(np.float64))
    succ = [e for e in episodes if side[e]["outcome"] == "success"]
    fail = [e for e in episodes if side[e]["outcome"] == "failure"]
    fail_onset = [e for e in fail if int(side[e]["failure_onset"]) >= 0]
    res: dict = {"dataset": str(ds.root), "model": getattr(model, "path", None) or model.name,
                 "episodes": len(episodes), "successes": len(succ), "failures": len(fail),
                 "sa_score": f"mean predicted progress over the last {tail} frames",
                 "fpl_rule": f"t* = min A (window {window}, eps {eps:g}) within ±{tolerance} frames of the "
                             "annotated onset",
                 "window": window, "eps": eps, "tolerance": tolerance, "tail": tail}
    if act_pred:
        pa, ta = np.concatenate(act_pred), np.concatenate(act_true)
        scale = ta.std(0)
        scale = np.where(scale > 1e-12, scale, 1.0)
        res["action_loss"] = m.smooth_l1(pa / scale, ta / scale)
    else:
        res["action_loss"] = None
    tgt = np.concatenate([target[ds.episode_slice(e)] for e in episodes]).astype(np.float64)
    res["progress_mse"] = float(np.mean((np.concatenate([preds[e] for e in episodes]) - tgt) ** 2))
    res["sa"] = (m.auroc([m.trajectory_score(preds[e], tail) for e in succ],
                         [m.trajectory_score(preds[e], tail) for e in fail]) if succ and fail else None)
    res["voc"] = m.voc([preds[e] for e in succ]) if succ else None
    if fail_onset:
        onsets = [int(side[e]["failure_onset"]) for e in fail_onset]
        res["fpl"] = m.fpl([preds[e] for e in fail_onset], onsets, window=window, eps=eps, tolerance=tolerance)
        detected = [m.detected_onset(preds[e], window, eps) for e in fail_onset]
        errs = [abs(t - o) for t, o in zip(detected, onsets, strict=True) if t >= 0]
        res["onset_error_mean"] = float(np.mean(errs)) if errs else None
        res["onset_missed"] = sum(1 for t in detected if t < 0)
    else:
        res["fpl"] = None
    res["per_episode"] = [{"episode": e, "outcome": side[e]["outcome"], "score": m.trajectory_score(preds[e], tail),
                           "failure_onset": int(side[e]["failure_onset"]),
                           "detected_onset": m.detected_onset(preds[e], window, eps)} for e in episodes]
    return res

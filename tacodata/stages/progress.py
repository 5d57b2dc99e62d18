"""progress: the value model's estimate p̂ as the column ``progress_pred`` (and, when the model
predicts them, its action estimates as ``action_pred``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.errors import TacoError
from tacodata.stats import Stats


def progress(src, model, *, out: Path, spec: str | None = None, progress=None):
    """A new version with ``progress_pred`` (float32) and, if predicted, ``action_pred`` (float32, 7)."""
    from tacodata.backends import EpisodeInput

    pred = np.empty(src.num_frames, dtype=np.float32)
    actions = None
    iterator = range(src.num_episodes) if progress is None else progress(range(src.num_episodes))
    for e in iterator:
        a, p = model.predict(EpisodeInput(src, e))
        sl = src.episode_slice(e)
        p = np.asarray(p, dtype=np.float32).reshape(-1)
        if len(p) != sl.stop - sl.start:
            raise TacoError(f"backend {model.name}: {len(p)} predictions for episode {e} "
                            f"of {sl.stop - sl.start} frames")
        if not np.isfinite(p).all():
            raise TacoError(f"backend {model.name}: non-finite progress for episode {e}")
        pred[sl] = p
        if a is not None:
            if actions is None:
                actions = np.zeros((src.num_frames, np.asarray(a).shape[1]), dtype=np.float32)
            actions[sl] = a
    cols = {"progress_pred": pred}
    if actions is not None:
        cols["action_pred"] = actions
    stats = Stats({"episodes": src.num_episodes, "frames": src.num_frames})
    return td.with_columns(src, cols, out, stage="progress", params={"model": spec or model.name}, stage_stats=stats)

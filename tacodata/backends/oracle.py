"""The ``oracle`` progress backend: copies the annotated target ``progress``.

Not a model. It lets anchor and label run before a value model is trained, and gives the
upper bound a value model is measured against (its onset estimates are the annotated ones,
up to the window rule). It predicts no actions.
"""

from __future__ import annotations

import numpy as np

from tacodata.errors import TacoError


class OracleProgress:
    name = "oracle"

    def __init__(self, arg: str | None = None):
        if arg:
            raise TacoError(f"the oracle backend takes no argument (got {arg!r})")

    def predict(self, episode) -> tuple[None, np.ndarray]:
        if getattr(episode, "imagined", False):
            raise TacoError("the oracle cannot label imagined segments (they have no annotated progress); "
                            "label them with a value model, e.g. --model idvm:CKPT")
        if "progress" not in episode.dataset.features:
            raise TacoError(f"{episode.dataset.root}: the oracle copies 'progress'; run `tacodata annotate` first")
        return None, episode.column("progress").astype(np.float32)

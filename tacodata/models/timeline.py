"""What the two visuo-tactile generators (vtdit, wan) share: the 4× causal temporal compression
of their video latents, the tactile tokens' temporal positions, and reading a config document."""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from tacodata.errors import TacoError


def latent_frames(num_frames: int, model: str) -> int:
    """f = 1 + (T − 1)/4: the first frame alone, then one latent frame per group of four."""
    if num_frames < 1 or (num_frames - 1) % 4:
        raise TacoError(f"{model}: a segment needs T = 1 + 4k frames, got {num_frames}")
    return 1 + (num_frames - 1) // 4


def tactile_positions(num_frames: int) -> np.ndarray:
    """ρ(i) = ⌈i/4⌉: the latent frame whose temporal rotation tactile token i shares."""
    i = np.arange(num_frames)
    return -(-i // 4)


def config_from_dict(cls, doc: dict, where: str, model: str):
    """``cls(**doc)`` for a config dataclass; unknown keys and bad values are one TacoError."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise TacoError(f"{where}: unknown {model} config keys {unknown}")
    try:
        return cls(**doc)
    except TypeError as exc:
        raise TacoError(f"{where}: {exc}") from None

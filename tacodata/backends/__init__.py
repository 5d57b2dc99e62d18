"""Model backends: protocols and a registry resolved from spec strings ``name[:arg]``.

Built-in backends are listed in ``BUILTIN``; a user's package adds its own through the
entry-point group ``tacodata.backends`` (``name = "module:factory"``), where ``factory(arg)``
returns the backend. ``resolve("oracle")``, ``resolve("idvm:ckpt/")``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np

from tacodata.errors import TacoError

GROUP = "tacodata.backends"
# name -> "module:factory"; factories take the spec's argument (or None).
BUILTIN: dict[str, str] = {
    "oracle": "tacodata.backends.oracle:OracleProgress",
    "idvm": "tacodata.backends.idvm:IDVMProgress",
    "sim": "tacodata.backends.sim:SimGenerator",
    "vtdit": "tacodata.backends.vtdit:VTDiTGenerator",
    "wan": "tacodata.backends.wan:WanGenerator",
    "remote": "tacodata.backends.remote:RemoteGenerator",
}


@dataclass
class EpisodeInput:
    """What a progress model sees of one episode; frames decode only when asked for."""

    dataset: object  # tacodata.dataset.Dataset
    episode: int
    camera: str | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @cached_property
    def frames(self) -> np.ndarray:
        return self.dataset.frames(self.episode, self.camera)

    @cached_property
    def tactile(self) -> np.ndarray:
        return self.column("observation.tactile")

    def column(self, name: str) -> np.ndarray:
        return self.dataset.column(name)[self.dataset.episode_slice(self.episode)]

    @property
    def length(self) -> int:
        return int(self.dataset.lengths[self.episode])


@runtime_checkable
class ProgressModel(Protocol):
    """Predicts per-frame actions (L, 7) or None, and signed progress (L,), for an episode."""

    name: str

    def predict(self, episode: EpisodeInput) -> tuple[np.ndarray | None, np.ndarray]: ...


@dataclass
class Anchor:
    """What a generator is conditioned on: one real frame of a failed rollout (I_t, F_t, l)."""

    episode: int  # in the source dataset
    frame: int  # t, within the episode
    task: str  # the instruction l
    image: np.ndarray  # (H, W, 3) uint8, the anchor frame of the first camera
    tactile: np.ndarray  # (12,) float32, F_t
    state: np.ndarray | None = None  # observation.state at t, if the dataset has it
    sim_state: np.ndarray | None = None  # observation.sim_state at t (simulated datasets)
    progress: float = float("nan")  # p̂[t]
    fps: int = 10
    # the simulated task the source was recorded in (its sim.json sidecar), for a simulator dataset:
    # tasks can share an instruction (the spring, servo and press boards do)
    scene: str | None = None


@dataclass
class Segment:
    """One imagined candidate of T = H + 1 frames; frame 0 is the anchor frame itself.

    ``extra`` holds generator-specific per-frame columns (e.g. ``action.commanded``, the sim
    generator's ground-truth commands), each (T, ...) float32.
    """

    frames: np.ndarray  # (T, H, W, 3) uint8
    tactile: np.ndarray  # (T, 12) float32
    state: np.ndarray | None = None  # (T, D) float32
    extra: dict[str, np.ndarray] = field(default_factory=dict)


def check_anchor(anchor: Anchor, horizon: int, model: str) -> tuple[np.ndarray, np.ndarray]:
    """(image, F₀) of an anchor a generator can sample from, or one TacoError saying what is wrong."""
    image = np.asarray(anchor.image)
    f0 = np.asarray(anchor.tactile, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise TacoError(f"{model}: the anchor image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if f0.shape != (12,) or not np.isfinite(f0).all():
        raise TacoError(f"{model}: the anchor tactile reading must be 12 finite values, got shape {f0.shape}")
    if int(horizon) < 1:
        raise TacoError(f"{model}: horizon must be at least 1, got {horizon}")
    return image, f0


def anchored_segments(frames: np.ndarray, tactile: np.ndarray, image: np.ndarray, f0: np.ndarray) -> list[Segment]:
    """Segments from a generator's (k, T, h, w, 3) uint8 frames and (k, T, 12) tactile, brought to
    the anchor image's size, with frame 0 and F₀ set to the real anchor's exactly (CONTRACT §4)."""
    import cv2

    h, w = image.shape[:2]
    out = []
    for fr, tac in zip(frames, tactile, strict=True):
        fr = fr.copy() if fr.shape[1:3] == (h, w) else np.stack(
            [cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR) for f in fr])
        fr[0] = image
        tac = np.array(tac, dtype=np.float32)
        tac[0] = f0
        out.append(Segment(frames=fr, tactile=tac))
    return out


@runtime_checkable
class Generator(Protocol):
    """Samples k candidate segments of ``horizon`` + 1 frames from an anchor, one per seed."""

    name: str

    def sample(self, anchor: Anchor, seeds: list[int], horizon: int) -> list[Segment]: ...


def _entry_points() -> dict[str, str]:
    from importlib.metadata import entry_points

    return {ep.name: ep.value for ep in entry_points(group=GROUP)}


def available() -> dict[str, str]:
    """All backend names (built-in and installed plug-ins) → their factory paths."""
    return {**_entry_points(), **BUILTIN}


def resolve(spec: str, kind: type | None = None):
    """Build the backend a spec string names; an unknown name lists the available ones."""
    if not spec or not isinstance(spec, str):
        raise TacoError("a backend spec is needed, e.g. 'oracle' or 'idvm:path/to/ckpt'")
    name, _, arg = spec.partition(":")
    table = available()
    target = table.get(name)
    if target is None:
        raise TacoError(f"unknown backend {name!r}; available: {', '.join(sorted(table))}")
    module, _, attr = target.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise TacoError(f"backend {name!r} ({target}) cannot be loaded: {exc}") from None
    backend = factory(arg or None)
    if kind is not None and not isinstance(backend, kind):
        raise TacoError(f"backend {name!r} is not a {kind.__name__}")
    return backend

"""What the two generator trainers (vtdit, wan) share before their models differ: option checks,
the camera, the seeded split of demonstrations, the resized episodes, their windows of T frames
and the tactile normalisation, and the torch thread count while training."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from tacodata.errors import TacoError


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch's CPU thread count set to ``threads`` (None: unchanged) inside the block, then restored."""
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def check_run(name: str, out: Path, val_fraction: float) -> None:
    """The checks every trainer makes first: a new checkpoint path and a held-out share in [0, 1)."""
    if Path(out).exists():
        raise TacoError(f"{out}: already exists (choose a new checkpoint path)")
    if not 0 <= val_fraction < 1:
        raise TacoError(f"{name} train: val fraction must be in [0, 1), got {val_fraction}")


def resolve_camera(ds, cfg) -> str:
    """``cfg.camera``, or the dataset's first camera; set on ``cfg`` (it is saved with the model)."""
    camera = cfg.camera or (ds.camera_keys[0] if ds.camera_keys else None)
    if camera is None or camera not in ds.camera_keys:
        raise TacoError(f"{ds.root}: camera {camera!r} not in the dataset (cameras: {ds.camera_keys})")
    cfg.camera = camera
    return camera


def demo_episodes(ds) -> list[int]:
    side = ds.episodes_sidecar
    eps = [int(e) for e, s in zip(side["episode_index"].to_pylist(), side["source"].to_pylist(), strict=True)
           if s == "demo"]
    if not eps:
        raise TacoError(f"{ds.root}: no demonstration episodes (source 'demo' in the episodes sidecar) to train on")
    return eps


def split_demos(ds, val_fraction: float, seed: int) -> tuple[np.random.Generator, list[int], list[int]]:
    """(the seeded generator, train episodes, held-out episodes): ``round(n × val_fraction)`` of the
    demonstrations are held out (none of a single one). The generator goes on to draw batches."""
    demos = demo_episodes(ds)
    rng = np.random.default_rng(seed)
    n_val = int(round(len(demos) * val_fraction)) if len(demos) > 1 else 0
    val_eps = sorted(int(e) for e in rng.choice(demos, n_val, replace=False)) if n_val else []
    return rng, [e for e in demos if e not in val_eps], val_eps


def resize_frames(frames: np.ndarray, height: int, width: int) -> np.ndarray:
    """(L, H, W, 3) uint8 → (L, height, width, 3) uint8 (area filter when shrinking)."""
    import cv2

    if frames.shape[1:3] == (height, width):
        return frames
    interp = cv2.INTER_AREA if frames.shape[1] > height else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (width, height), interpolation=interp) for f in frames])


def load_episodes(ds, episodes: list[int], height: int, width: int, camera: str, progress=None) -> list[dict]:
    """Frames (resized) and tactile readings of each episode, with its task."""
    if "observation.tactile" not in ds.features:
        raise TacoError(f"{ds.root}: no 'observation.tactile' feature")
    tactile = ds.column("observation.tactile").astype(np.float32)
    out = []
    for ep in episodes:
        out.append({"episode": ep, "frames": resize_frames(ds.frames(ep, camera), height, width),
                    "tactile": tactile[ds.episode_slice(ep)], "task": ds.episode_task(ep)})
        if progress:
            progress()
    return out


def windows(episodes: list[dict], length: int, stride: int = 1) -> list[tuple[int, int]]:
    """(episode position, start) of every window of ``length`` frames."""
    return [(i, s) for i, e in enumerate(episodes) for s in range(0, len(e["frames"]) - length + 1, stride)]


def train_windows(ds, episodes: list[dict], length: int, stride: int) -> list[tuple[int, int]]:
    """:func:`windows` of the training episodes; none at all is the user's error (a horizon too long)."""
    wins = windows(episodes, length, stride)
    if not wins:
        longest = max(len(e["frames"]) for e in episodes)
        raise TacoError(f"{ds.root}: no training window of T = {length} frames (longest demo episode has {longest}); "
                        "use a shorter --horizon")
    return wins


def tactile_norm(episodes: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and standard deviation (at least 0.01) of the training tactile readings."""
    all_tac = np.concatenate([e["tactile"] for e in episodes])
    return all_tac.mean(axis=0), np.maximum(all_tac.std(axis=0), 1e-2)

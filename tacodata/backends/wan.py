"""The ``wan`` generator backend: ``wan:CKPT`` samples from a checkpoint of ``tacodata wan train``.

The model is Wan2.2-TI2V-5B (diffusers) with LoRA and tactile tokens (``tacodata.models.wan``);
the checkpoint names the local diffusers directory of the base weights. Like ``vtdit``: the anchor
image is resized to the model's resolution, decoded frames are resized back, frame 0 and tactile
row 0 are the anchor's own, and a horizon that is not a multiple of 4 is sampled at the next one
and cut. On a GPU host, ``tacodata serve wan:CKPT`` shares it and ``remote:URL`` samples it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tacodata.backends import Anchor, Segment, anchored_segments, check_anchor
from tacodata.errors import TacoError


class WanGenerator:
    """Video and tactile of K candidates in one batched pass per anchor, one noise draw per seed."""

    name = "wan"

    def __init__(self, arg: str | None, device: str | None = None, steps: int | None = None, batch: int = 8,
                 guidance: float | None = None):
        """``steps``: Euler steps (default: the checkpoint's); ``batch``: seeds integrated together;
        ``guidance``: classifier-free guidance scale (default: the checkpoint's, 1 = off)."""
        import torch

        from tacodata.models.wan import load_checkpoint

        if not arg:
            raise TacoError("wan: a checkpoint is needed, e.g. 'wan:ckpt/wan' (train one with `tacodata wan train`)")
        self.path = Path(arg)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if steps is not None and int(steps) < 1:
            raise TacoError(f"wan: steps must be at least 1, got {steps}")
        if int(batch) < 1:
            raise TacoError(f"wan: batch must be at least 1, got {batch}")
        self.model, self.meta = load_checkpoint(self.path, self.device)
        if guidance is not None:
            self.model.cfg.guidance = float(guidance)
        self.steps, self.batch = steps, int(batch)
        # a Ray runner gives each actor a GPU when sampling on one
        self.resources = {"num_cpus": 1, "num_gpus": 1 if self.device.type == "cuda" else 0}

    def sample(self, anchor: Anchor, seeds: list[int], horizon: int) -> list[Segment]:
        import torch

        from tacodata.models.generator_data import resize_frames

        image, f0 = check_anchor(anchor, horizon, "wan")
        if not seeds:
            return []
        horizon = int(horizon)
        cfg = self.model.cfg
        if horizon > cfg.horizon:
            import warnings

            warnings.warn(f"wan: horizon {horizon} is longer than the {cfg.horizon} frames {self.path} was trained "
                          f"on; samples degrade beyond it", stacklevel=2)
        num = 1 + 4 * -(-horizon // 4)
        small = resize_frames(image[None], cfg.height, cfg.width)[0]
        img = torch.as_tensor(small).permute(2, 0, 1).float() / 255.0
        frames, tactile = self.model.sample(img, torch.as_tensor(f0), anchor.task, [int(s) for s in seeds], num,
                                            self.steps, self.batch)
        frames = (frames[:, : horizon + 1] * 255).round().to(torch.uint8).permute(0, 1, 3, 4, 2).cpu().numpy()
        tactile = tactile[:, : horizon + 1].cpu().numpy().astype(np.float32)
        return anchored_segments(frames, tactile, image, f0)

"""The ``vtdit`` generator backend: ``vtdit:CKPT`` samples candidates from a trained checkpoint.

The anchor image is resized to the model's size to condition the first latent frame; decoded
frames are resized back to the anchor's size, and frame 0 and tactile row 0 are the anchor's own
image and F_0 (not their reconstructions). A horizon that is not a multiple of 4 is sampled at
the next multiple of 4 and cut, since the autoencoder groups frames in fours. Longer horizons than
the checkpoint was trained on run (RoPE has no fixed length) but degrade, so they warn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tacodata.backends import Anchor, Segment, anchored_segments, check_anchor
from tacodata.errors import TacoError


class VTDiTGenerator:
    """Joint video–tactile flow model; one batched sampling pass per anchor, one noise draw per seed."""

    name = "vtdit"

    def __init__(self, arg: str | None, device: str | None = None, steps: int | None = None):
        import torch

        from tacodata.models.vtdit import load_checkpoint

        if not arg:
            raise TacoError("vtdit: a checkpoint is needed, e.g. 'vtdit:ckpt/vtdit' (train one with "
                            "`tacodata vtdit train`)")
        self.path = Path(arg)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model, self.meta = load_checkpoint(self.path, self.device)
        self.steps = steps

    def sample(self, anchor: Anchor, seeds: list[int], horizon: int) -> list[Segment]:
        import torch

        from tacodata.models.vtdit_train import resize_frames

        image, f0 = check_anchor(anchor, horizon, "vtdit")
        if not seeds:
            return []
        horizon = int(horizon)
        if horizon > self.model.cfg.horizon:
            import warnings

            warnings.warn(f"vtdit: horizon {horizon} is longer than the {self.model.cfg.horizon} frames {self.path} "
                          f"was trained on; samples degrade beyond it (train with --horizon {horizon})",
                          stacklevel=2)
        num = 1 + 4 * -(-horizon // 4)
        size = self.model.cfg.image_size
        small = resize_frames(image[None], size)[0]
        img = torch.as_tensor(small, device=self.device).permute(2, 0, 1).float() / 255.0
        tac0 = torch.as_tensor(f0, device=self.device)
        frames, tactile = self.model.sample(img, tac0, anchor.task, [int(s) for s in seeds], num, self.steps)
        frames = (frames[:, : horizon + 1].clamp(0, 1) * 255).round().to(torch.uint8)
        frames = frames.permute(0, 1, 3, 4, 2).cpu().numpy()
        tactile = tactile[:, : horizon + 1].cpu().numpy().astype(np.float32)
        return anchored_segments(frames, tactile, image, f0)


def contact_strip(real: tuple[np.ndarray, np.ndarray], candidates: list[tuple[np.ndarray, np.ndarray]],
                  out: Path, cell: int = 64) -> Path:
    """A PNG: the real continuation, then one row per candidate; a last column plots fz (left, right)."""
    import cv2

    rows = [real, *candidates]
    n = max(len(f) for f, _ in rows)
    fz = [2, 8]  # left.fz, right.fz
    lo = min(float(t[:, fz].min()) for _, t in rows)
    hi = max(float(t[:, fz].max()) for _, t in rows)
    span = max(hi - lo, 1e-6)
    width = 2 * cell

    def plot(tac: np.ndarray, color, img: np.ndarray) -> None:
        for ch, shade in zip(fz, (1.0, 0.6), strict=True):
            xs = np.linspace(4, width - 4, n)[: len(tac)]
            ys = cell - 4 - (tac[:, ch] - lo) / span * (cell - 8)
            pts = np.stack([xs, ys], axis=1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, tuple(int(c * shade) for c in color), 1, cv2.LINE_AA)

    strip = []
    for r, (frames, tac) in enumerate(rows):
        cells = [cv2.resize(f, (cell, cell), interpolation=cv2.INTER_NEAREST) for f in frames]
        cells += [np.full((cell, cell, 3), 255, np.uint8)] * (n - len(frames))
        panel = np.full((cell, width, 3), 255, np.uint8)
        plot(real[1], (170, 170, 170), panel)
        if r:
            plot(tac, (200, 60, 30), panel)
        line = np.concatenate(cells + [panel], axis=1)
        line[:, :2] = (0, 0, 0) if r == 0 else (255, 255, 255)
        strip.append(np.pad(line, ((1, 1), (0, 0), (0, 0)), constant_values=255))
    image = np.concatenate(strip, axis=0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise TacoError(f"{out}: could not write the PNG")
    return out

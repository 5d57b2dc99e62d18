"""The ``idvm`` progress backend: a trained IDVM checkpoint (``idvm:CKPT``).

Predicts per-frame actions (7, in the dataset's units) and signed progress from each frame and
its tactile reading, in mini-batches. torch loads on first use, not at import.
"""

from __future__ import annotations

import numpy as np

from tacodata.errors import TacoError


class IDVMProgress:
    name = "idvm"

    def __init__(self, arg: str | None = None, *, batch_size: int = 64, device: str | None = None):
        if not arg:
            raise TacoError("the idvm backend needs a checkpoint: --model idvm:PATH (written by `tacodata idvm train`)")
        import torch

        from tacodata.models.idvm import load_checkpoint

        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model, self.meta = load_checkpoint(arg, self.device)
        self.path = arg
        self.batch_size = batch_size

    @property
    def config(self):
        return self.model.config

    def predict(self, episode) -> tuple[np.ndarray, np.ndarray]:
        from tacodata.models.idvm import predict_arrays

        ds = episode.dataset
        cam = self.config.camera
        if cam is not None and cam not in ds.camera_keys:
            raise TacoError(f"{ds.root}: no camera {cam!r}, which the checkpoint {self.path} was trained on "
                            f"(cameras: {', '.join(ds.camera_keys) or 'none'})")
        if "observation.tactile" in ds.features:
            tactile = episode.tactile
        elif not self.config.use_tactile:
            tactile = np.zeros((episode.length, 12), dtype=np.float32)  # unused by a --no-tactile model
        else:
            raise TacoError(f"{ds.root}: no column 'observation.tactile' (this IDVM was trained with tactile input)")
        frames = ds.frames(episode.episode, cam)
        return predict_arrays(self.model, frames, tactile, batch_size=self.batch_size, device=self.device)

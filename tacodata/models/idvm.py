"""The inverse dynamics and value model (IDVM) of the paper's Section 3.1 and Appendix B.

One RGB frame I_t and its tactile reading F_t (12,) give an action â_t (7,) and a signed progress
p̂_t: (â_t, p̂_t) = U(I_t, F_t). With ``frames`` = 2 (a deviation, docs/contract.md §10.4) the model
also sees the next frame: U(I_t, I_{t+1}, F_t, F_{t+1}), a true inverse dynamics model, since one
frame shows where the arm is but not where it goes next; the last frame of a sequence is paired
with itself. The visual pathway is a backbone's patch-feature map followed by a
direction-aware decoder (four dilated-convolution branches and angle-sensitive pooling), the
tactile pathway an MLP 12 → 128 → 256; the two embeddings are concatenated and feed an action head
(hidden 512 → 7) and a progress head (hidden 256 → 1). Loss: SmoothL1(â, a) + (p̂ − p)².

Backbones: ``cnn`` (a small CNN trained from scratch with the rest; the default, practical on a
CPU) and ``dinov2:PATH`` (``Dinov2WithRegistersModel`` through ``transformers``, loaded from a
local directory only: nothing is downloaded; frozen, or with its last ``tune_blocks`` blocks and
final norm fine-tuned). Checkpoints are a directory with ``model.safetensors`` (the trained weights,
fine-tuned DINOv2 blocks included; the frozen rest of DINOv2 is not copied, its path is recorded) and
``config.json``
(architecture, input normalization, training record). Nothing is unpickled (CONTRACT §7).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from tacodata.errors import TacoError
from tacodata.models.generator_data import torch_threads

FORMAT = "tacodata-idvm"
VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]


@dataclass
class IDVMConfig:
    """Architecture and input normalization; saved as JSON next to the weights."""

    backbone: str = "cnn"  # "cnn" or "dinov2:/local/path"
    frames: int = 1  # 1: U(I_t, F_t), the paper's; 2: U(I_t, I_{t+1}, F_t, F_{t+1})
    tune_blocks: int = 0  # dinov2: fine-tune its last N transformer blocks (0: all frozen)
    image_size: int = 64
    use_tactile: bool = True
    camera: str | None = None
    cnn_width: int = 64
    decoder_width: int = 64
    dilations: tuple[int, ...] = (1, 2, 3, 4)
    angle_bins: int = 8
    visual_dim: int = 1024
    tactile_hidden: int = 128
    tactile_dim: int = 256
    action_hidden: int = 512
    progress_hidden: int = 256
    action_dim: int = 7
    image_mean: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    image_std: list[float] = field(default_factory=lambda: [0.25, 0.25, 0.25])
    tactile_mean: list[float] = field(default_factory=lambda: [0.0] * 12)
    tactile_std: list[float] = field(default_factory=lambda: [1.0] * 12)
    action_mean: list[float] = field(default_factory=lambda: [0.0] * 7)
    action_std: list[float] = field(default_factory=lambda: [1.0] * 7)

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> IDVMConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise TacoError(f"{where}: unknown IDVM config keys {unknown}")
        d = dict(d)
        if "dilations" in d:
            d["dilations"] = tuple(int(x) for x in d["dilations"])
        cfg = cls(**d)
        cfg.check(where)
        return cfg

    def check(self, where: str = "config") -> None:
        if self.backbone != "cnn" and not self.backbone.startswith("dinov2:"):
            raise TacoError(f"{where}: backbone must be 'cnn' or 'dinov2:PATH', got {self.backbone!r}")
        if self.frames not in (1, 2):
            raise TacoError(f"{where}: frames must be 1 (I_t) or 2 (I_t and I_t+1), got {self.frames!r}")
        if self.image_size < 16 or self.image_size > 1024:
            raise TacoError(f"{where}: image size must be 16–1024 px, got {self.image_size}")
        if not isinstance(self.tune_blocks, int) or self.tune_blocks < 0:
            raise TacoError(f"{where}: tune_blocks must be a non-negative integer, got {self.tune_blocks!r}")
        if self.tune_blocks and not self.backbone.startswith("dinov2:"):
            raise TacoError(f"{where}: tune_blocks fine-tunes DINOv2 blocks; the {self.backbone!r} backbone has none")
        if self.backbone.startswith("dinov2:") and self.image_size % 14:
            raise TacoError(f"{where}: the dinov2 backbone needs an image size divisible by 14 "
                            f"(patch size), got {self.image_size}")
        if len(self.dilations) != 4:
            raise TacoError(f"{where}: the direction-aware decoder has four branches, got dilations {self.dilations}")
        for name, n in (("image_mean", 3), ("image_std", 3), ("tactile_mean", 12), ("tactile_std", 12),
                        ("action_mean", self.action_dim), ("action_std", self.action_dim)):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (n,) or not np.isfinite(v).all():
                raise TacoError(f"{where}: {name} must be {n} finite numbers")
            if name.endswith("std") and (v <= 0).any():
                raise TacoError(f"{where}: {name} must be positive")


# ---- visual pathway ------------------------------------------------------------------------------
class SmallCNN(nn.Module):
    """A four-block CNN: (B, 3·n, S, S) → a (B, C, S/8, S/8) feature map, trained from scratch."""

    def __init__(self, width: int = 128, in_channels: int = 3):
        super().__init__()
        chans = [in_channels, width // 4, width // 2, width // 2, width]
        strides = [2, 2, 1, 2]
        layers = []
        for cin, cout, s in zip(chans[:-1], chans[1:], strides, strict=True):
            layers += [nn.Conv2d(cin, cout, 3, stride=s, padding=1), nn.GroupNorm(8, cout), nn.GELU()]
        self.net = nn.Sequential(*layers)
        self.out_channels = width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def check_dinov2(path: str) -> Path:
    """The local DINOv2 directory, or a clear error when transformers or the weights are missing."""
    p = Path(path).expanduser()
    try:
        import transformers  # noqa: F401
    except ImportError:
        raise TacoError("idvm: the dinov2 backbone needs the 'transformers' package, which is not installed "
                        "(use the default --backbone cnn)") from None
    if not (p / "config.json").is_file():
        raise TacoError(f"idvm: {p}: no DINOv2 weights there (expected a local transformers model directory "
                        "with config.json and the weights; nothing is downloaded)")
    return p


class Dinov2Backbone(nn.Module):
    """DINOv2-with-registers patch features (B, C, S/14, S/14), from a local directory.

    Frozen by default; with ``tune_blocks`` = N the last N transformer blocks and the final norm are
    submodules (trained and saved in the IDVM checkpoint), while the embeddings and earlier blocks
    stay frozen outside the module tree (neither trained nor saved; the checkpoint records the path).
    """

    def __init__(self, path: str, tune_blocks: int = 0):
        super().__init__()
        p = check_dinov2(path)
        from transformers import AutoModel
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
        try:
            model = AutoModel.from_pretrained(str(p), local_files_only=True)
        except (OSError, ValueError) as exc:
            raise TacoError(f"idvm: {p}: cannot load DINOv2 from there: {exc}") from None
        cfg = model.config
        layers = getattr(getattr(model, "encoder", None), "layer", None)
        if layers is None or not hasattr(model, "embeddings") or not hasattr(cfg, "patch_size"):
            raise TacoError(f"idvm: {p}: not a DINOv2 model (model type {getattr(cfg, 'model_type', '?')!r})")
        if tune_blocks > len(layers):
            raise TacoError(f"idvm: tune_blocks {tune_blocks} but {p} has only {len(layers)} blocks")
        self.skip = 1 + int(getattr(cfg, "num_register_tokens", 0))  # CLS and registers before the patches
        self.patch = int(cfg.patch_size)
        self.out_channels = int(cfg.hidden_size)
        model.requires_grad_(False).eval()
        self._frozen = [model]  # a plain list: not a submodule, so not trained and not saved
        n = int(tune_blocks)
        self._frozen_layers = list(layers[:len(layers) - n])
        if n:
            self.tuned = nn.ModuleList(layers[len(layers) - n:])
            self.norm = model.layernorm
            self.tuned.requires_grad_(True)
            self.norm.requires_grad_(True)
        else:
            self.tuned, self.norm = None, None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        model = self._frozen[0]
        if next(model.embeddings.parameters()).device != x.device:
            model.to(x.device)
        with torch.no_grad():
            h = model.embeddings(x)
            for layer in self._frozen_layers:
                h = layer(h)
            if self.tuned is None:
                h = model.layernorm(h)
        if self.tuned is not None:
            for layer in self.tuned:
                h = layer(h)
            h = self.norm(h)
        tokens = h[:, self.skip:]
        gh, gw = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        return tokens.transpose(1, 2).reshape(x.shape[0], -1, gh, gw)


def angle_bins(h: int, w: int, bins: int, device=None) -> torch.Tensor:
    """(bins, h·w) averaging weights: cell (i, j) belongs to the sector of its angle about the centre."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32) - (h - 1) / 2,
                            torch.arange(w, dtype=torch.float32) - (w - 1) / 2, indexing="ij")
    ang = torch.atan2(ys, xs)  # (-pi, pi]
    idx = ((ang + math.pi) / (2 * math.pi) * bins).long().clamp_(0, bins - 1).reshape(-1)
    onehot = F.one_hot(idx, bins).T.float()  # (bins, h*w)
    return (onehot / onehot.sum(1, keepdim=True).clamp_min(1.0)).to(device)


class DirectionAwareDecoder(nn.Module):
    """Four dilated 3×3 branches (growing receptive fields), fused, then angle-sensitive pooling.

    Pooling averages the fused map over ``bins`` angular sectors about the image centre (so the
    embedding keeps where a feature is, not only that it is there), plus a global mean and max;
    a linear layer maps the pooled vector to the visual embedding.
    """

    def __init__(self, in_ch: int, width: int, out_dim: int, dilations=(1, 2, 3, 4), bins: int = 8):
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(in_ch, width, 1), nn.GroupNorm(8, width), nn.GELU())
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Conv2d(width, width // 2, 3, padding=d, dilation=d), nn.GroupNorm(8, width // 2),
                          nn.GELU()) for d in dilations)
        self.fuse = nn.Sequential(nn.Conv2d(len(dilations) * (width // 2), width, 1), nn.GroupNorm(8, width))
        self.bins = bins
        self.proj = nn.Sequential(nn.Linear((bins + 2) * width, out_dim), nn.LayerNorm(out_dim), nn.GELU())

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        x = self.reduce(fmap)
        x = F.gelu(x + self.fuse(torch.cat([b(x) for b in self.branches], dim=1)))
        b, c, h, w = x.shape
        flat = x.reshape(b, c, h * w)
        sectors = torch.einsum("bcn,kn->bkc", flat, angle_bins(h, w, self.bins, x.device))
        pooled = torch.cat([sectors.reshape(b, -1), flat.mean(-1), flat.amax(-1)], dim=1)
        return self.proj(pooled)


# ---- the model -------------------------------------------------------------------------------------
def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


class IDVM(nn.Module):
    """U(I_t, F_t) → (normalized action (B, 7), signed progress (B,)).

    ``forward`` takes images as float (B, 3·frames, S, S) in [0, 1] (I_t, then I_{t+1}) and raw
    tactile (B, 12·frames); input normalization (from the config) happens inside, so a checkpoint
    is self-contained. With two frames the CNN sees I_t and I_{t+1} − I_t stacked (early fusion:
    a motion of a pixel or less survives only before the first stride), DINOv2 each frame apart,
    its features then stacked with their difference.
    """

    def __init__(self, config: IDVMConfig):
        super().__init__()
        config.check()
        self.config = config
        n = config.frames
        if config.backbone == "cnn":
            self.backbone = SmallCNN(config.cnn_width, 3 * n)
            feat = self.backbone.out_channels
        else:
            self.backbone = Dinov2Backbone(config.backbone.partition(":")[2], config.tune_blocks)
            feat = self.backbone.out_channels * n
        self.decoder = DirectionAwareDecoder(feat, config.decoder_width, config.visual_dim,
                                             config.dilations, config.angle_bins)
        fused = config.visual_dim
        if config.use_tactile:
            self.tactile = _mlp(12 * n, config.tactile_hidden, config.tactile_dim)
            fused += config.tactile_dim
        self.action_head = _mlp(fused, config.action_hidden, config.action_dim)
        self.progress_head = _mlp(fused, config.progress_hidden, 1)
        for name in ("image_mean", "image_std", "tactile_mean", "tactile_std", "action_mean", "action_std"):
            t = torch.tensor(getattr(config, name), dtype=torch.float32)
            if not name.startswith("action"):  # one copy per input frame
                t = t.repeat(n)
            self.register_buffer(name, t.reshape(1, 3 * n, 1, 1) if name.startswith("image") else t.reshape(1, -1),
                                 persistent=False)

    def _visual(self, x: torch.Tensor) -> torch.Tensor:
        if self.config.frames == 1:
            return self.backbone(x)
        now, nxt = x[:, :3], x[:, 3:]
        if isinstance(self.backbone, SmallCNN):
            return self.backbone(torch.cat([now, nxt - now], dim=1))
        f_now, f_nxt = self.backbone(now), self.backbone(nxt)
        return torch.cat([f_now, f_nxt - f_now], dim=1)

    def forward(self, images: torch.Tensor, tactile: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.decoder(self._visual((images - self.image_mean) / self.image_std))
        if self.config.use_tactile:
            z = torch.cat([z, self.tactile((tactile - self.tactile_mean) / self.tactile_std)], dim=1)
        return self.action_head(z), self.progress_head(z).squeeze(-1)

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def denormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.action_std + self.action_mean


def loss_fn(model: IDVM, images, tactile, actions, progress) -> tuple[torch.Tensor, dict]:
    """L_IDV = SmoothL1(â, a) + (p̂ − p)², the action term on standardized actions."""
    a_hat, p_hat = model(images, tactile)
    la = F.smooth_l1_loss(a_hat, model.normalize_actions(actions))
    lp = F.mse_loss(p_hat, progress)
    return la + lp, {"action": float(la.detach()), "progress": float(lp.detach())}


def prepare_images(frames: np.ndarray, size: int) -> torch.Tensor:
    """(N, H, W, 3) uint8 → (N, 3, size, size) float in [0, 1] (antialiased resize when needed)."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x


def next_index(lengths) -> np.ndarray:
    """For each frame of consecutive sequences of these lengths, the index of the frame after it
    in the same sequence; a sequence's last frame is its own (the two-frame IDVM's pair)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    idx = np.arange(int(lengths.sum()), dtype=np.int64) + 1
    ends = np.cumsum(lengths) - 1
    idx[ends[lengths > 0]] = ends[lengths > 0]
    return idx


@torch.no_grad()
def predict_arrays(model: IDVM, frames: np.ndarray, tactile: np.ndarray, *, batch_size: int = 64,
                   device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Actions (N, 7) in the dataset's units and progress (N,), float32, in mini-batches; the N
    frames are one sequence in time order (a two-frame model pairs each with the next).

    On a CPU this runs on one intra-op thread, so the labels do not depend on how many threads
    the process has: a Ray worker runs one, the local runner as many as the machine has cores,
    and on an AMD EPYC host the two differed in the last bit of 24 % of the action labels."""
    model.eval()
    n, k = len(frames), model.config.frames
    nxt = next_index([n])
    tactile = np.asarray(tactile, dtype=np.float32)
    actions = np.empty((n, model.config.action_dim), dtype=np.float32)
    progress = np.empty(n, dtype=np.float32)
    with torch_threads(1 if torch.device(device).type == "cpu" else None):
        for s in range(0, n, batch_size):
            e = min(n, s + batch_size)
            # a two-frame model also needs the frame after the batch: each frame is resized once
            x = prepare_images(frames[s:min(n, e + k - 1)], model.config.image_size)
            img, tac = x[:e - s], tactile[s:e]
            if k == 2:
                img = torch.cat([img, x[nxt[s:e] - s]], dim=1)
                tac = np.concatenate([tac, tactile[nxt[s:e]]], axis=1)
            a, p = model(img.to(device), torch.as_tensor(tac, device=device))
            actions[s:s + batch_size] = model.denormalize_actions(a).cpu().numpy()
            progress[s:s + batch_size] = p.cpu().numpy()
    return actions, progress


# ---- checkpoints -------------------------------------------------------------------------------------
def save_checkpoint(model: IDVM, path: Path, training: dict | None = None) -> Path:
    """Write ``path/model.safetensors`` and ``path/config.json``; ``path`` must not exist."""
    from tacodata.models import checkpoint

    cfg = asdict(model.config)
    cfg["dilations"] = list(cfg["dilations"])
    return checkpoint.save(model, cfg, path, fmt=FORMAT, version=VERSION, training=training)


def read_config(path: Path) -> dict:
    """The checkpoint's config.json document, checked for format and version."""
    from tacodata.models import checkpoint

    return checkpoint.read_doc(path, fmt=FORMAT, version=VERSION, kind="an IDVM", command="tacodata idvm train")


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> tuple[IDVM, dict]:
    """(model in eval mode, config.json document). Safetensors only: no code runs on load."""
    from tacodata.models import checkpoint

    path = Path(path)
    doc = read_config(path)
    model = IDVM(IDVMConfig.from_dict(doc["config"], str(path / CONFIG)))
    checkpoint.load_weights(model, path)
    return model.to(device).eval(), doc

"""The joint visuo-tactile generator of the paper's Section 3.1 and Appendix B, at CPU size.

A segment of T = 1 + 4k frames and its tactile readings F (T, 12) are generated together:

- a small video autoencoder compresses time 4×, causally: the first frame is encoded alone, then
  each group of four frames into one latent frame, so f = 1 + (T − 1)/4 latent frames
  (``latent_frames``); space is compressed by 2 per encoder stage;
- the latents are cut into p×p patches (video tokens X^v), the tactile readings go through an MLP
  tokenizer T_η (tactile tokens X^f, one per frame), and one DiT runs bidirectional self-attention
  over the sequence [X^v; X^f];
- attention uses 3-D RoPE (time, row, column) on video tokens; tactile token i gets the temporal
  rotation of latent frame ρ(i) = ⌈i/4⌉ and the identity (1 + 0j) on both spatial axes;
- video and tactile share one flow-matching time t: x_t = t·ξ1 + (1 − t)·ξ0 (ξ1 clean, ξ0 noise),
  the model predicts u ≈ ξ1 − ξ0, and the loss is MSE_v + λ_f·MSE_f;
- first-frame anchoring: the first latent frame (the anchor image's latent) and the first tactile
  token (F_0) stay clean in training and sampling, and are not in the loss; the task instruction
  conditions every block (a bag of hashed words: no text model is downloaded);
- sampling integrates the flow with Euler steps from one noise draw per seed (each seed has its own
  ``torch.Generator``), the tactile head H_η maps tactile outputs back to 12-D, and the decoder maps
  latents back to frames.

All sizes live in ``VTDiTConfig`` (saved as JSON next to safetensors weights), so the same code
runs the paper's T = 49, d = 3072 on GPUs; the defaults train in minutes on two CPU cores.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from tacodata.errors import TacoError
from tacodata.models.timeline import config_from_dict, tactile_positions  # noqa: F401 - re-exported
from tacodata.models.timeline import latent_frames as _latent_frames

FORMAT = "tacodata-vtdit"
VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
TACTILE_DIM = 12


@dataclass
class VTDiTConfig:
    """Architecture sizes; the defaults are the CPU configuration."""

    image_size: int = 32  # frames are resized to image_size × image_size
    horizon: int = 8  # training windows have T = horizon + 1 frames; a multiple of 4
    ae_channels: tuple[int, ...] = (16, 32)  # encoder widths; each stage halves the image side
    latent_channels: int = 8
    patch: int = 2  # video tokens are patch × patch latent pixels
    dim: int = 128  # DiT hidden size d
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    tactile_hidden: int = 128  # T_η: 12 → hidden → d
    task_buckets: int = 1024  # hashed-word vocabulary of the task embedding
    lambda_f: float = 1.0  # weight of the tactile flow-matching term
    sample_steps: int = 20  # Euler steps when sampling
    rope_theta: float = 10000.0
    camera: str | None = None

    def __post_init__(self):
        self.ae_channels = tuple(int(c) for c in self.ae_channels)
        problems = []
        if self.horizon < 4 or self.horizon % 4:
            problems.append(f"horizon must be a positive multiple of 4 (T = 1 + 4k), got {self.horizon}")
        if self.image_size % (self.downsample * self.patch):
            problems.append(f"image_size {self.image_size} must be a multiple of {self.downsample * self.patch} "
                            f"(2^{len(self.ae_channels)} × patch {self.patch})")
        if not self.ae_channels or any(c % 8 for c in self.ae_channels):
            problems.append(f"ae_channels must be a non-empty list of multiples of 8, got {list(self.ae_channels)}")
        if self.dim % self.heads:
            problems.append(f"dim {self.dim} must be a multiple of heads {self.heads}")
        elif self.head_dim % 2 or self.head_dim < 8:
            problems.append(f"the head size dim/heads = {self.head_dim} must be even and at least 8")
        if problems:
            raise TacoError("vtdit config: " + "; ".join(problems))

    @property
    def downsample(self) -> int:
        return 2 ** len(self.ae_channels)

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    @property
    def latent_side(self) -> int:
        return self.image_size // self.downsample

    @property
    def tokens_per_latent_frame(self) -> int:
        return (self.latent_side // self.patch) ** 2

    @classmethod
    def from_dict(cls, doc: dict, where: str = "config") -> VTDiTConfig:
        return config_from_dict(cls, doc, where, "vtdit")


# ---- shapes and positions ----------------------------------------------------------------------
def latent_frames(num_frames: int) -> int:
    """f = 1 + (T − 1)/4 (see :mod:`tacodata.models.timeline`)."""
    return _latent_frames(num_frames, "vtdit")


def rope_split(head_dim: int) -> tuple[int, int, int]:
    """Channels of a head given to (time, row, column) rotations; each is even."""
    s = 2 * (head_dim // 6)
    return head_dim - 2 * s, s, s


def _axis_angles(pos: torch.Tensor, dims: int, theta: float) -> torch.Tensor:
    freqs = theta ** (-torch.arange(0, dims, 2, dtype=torch.float64) / dims)
    return pos.to(torch.float64)[:, None] * freqs[None, :]


def rope_angles(num_frames: int, grid: int, head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """Rotation angles (N_v + T, head_dim/2) for the sequence [X^v; X^f].

    Video token (t, y, x) rotates by t, y and x on its three channel groups; tactile token i rotates
    by ρ(i) on the time group and by angle 0 (the identity 1 + 0j) on both spatial groups.
    """
    dt, dh, dw = rope_split(head_dim)
    f = latent_frames(num_frames)
    t, y, x = torch.meshgrid(torch.arange(f), torch.arange(grid), torch.arange(grid), indexing="ij")
    video = torch.cat([_axis_angles(t.flatten(), dt, theta), _axis_angles(y.flatten(), dh, theta),
                       _axis_angles(x.flatten(), dw, theta)], dim=1)
    rho = torch.as_tensor(tactile_positions(num_frames))
    tactile = torch.cat([_axis_angles(rho, dt, theta), torch.zeros(num_frames, (dh + dw) // 2, dtype=torch.float64)],
                        dim=1)
    return torch.cat([video, tactile], dim=0)


def apply_rope(x: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs (2k, 2k+1) of x (..., N, D) by angles (N, D/2): a norm-preserving map."""
    cos = torch.cos(angles).to(x.dtype)
    sin = torch.sin(angles).to(x.dtype)
    a, b = x[..., 0::2], x[..., 1::2]
    return torch.stack([a * cos - b * sin, a * sin + b * cos], dim=-1).flatten(-2)


def task_ids(task: str, buckets: int) -> list[int]:
    """Hashed words of the instruction (and the whole string), stable across runs and machines."""
    words = re.findall(r"[a-z0-9]+", task.lower()) + ["\0" + task.strip().lower()]
    return [int.from_bytes(hashlib.blake2b(w.encode(), digest_size=8).digest(), "little") % buckets for w in words]


# ---- the video autoencoder ---------------------------------------------------------------------
class VideoAE(nn.Module):
    """Frames (B, T, 3, S, S) in [0, 1] ↔ latents (B, C, f, s, s), with 4× causal temporal compression.

    Each frame goes through a shared 2-D encoder; the first frame's features map to latent frame 0,
    each following group of four frames' features (concatenated on channels) to one latent frame.
    The decoder mirrors this: latent frame 0 → one frame, every other latent frame → four frames.
    """

    def __init__(self, cfg: VTDiTConfig):
        super().__init__()
        chans = cfg.ae_channels
        enc, c_in = [], 3
        for c in chans:
            enc += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.GroupNorm(8, c), nn.SiLU(),
                    nn.Conv2d(c, c, 3, padding=1), nn.SiLU()]
            c_in = c
        self.enc = nn.Sequential(*enc)
        top, lat = chans[-1], cfg.latent_channels
        self.first_in = nn.Conv2d(top, lat, 3, padding=1)
        self.group_in = nn.Conv2d(4 * top, lat, 3, padding=1)
        self.first_out = nn.Conv2d(lat, top, 3, padding=1)
        self.group_out = nn.Conv2d(lat, 4 * top, 3, padding=1)
        dec = []
        rev = list(chans[::-1]) + [chans[0]]
        for c, c_next in zip(rev[:-1], rev[1:], strict=True):
            dec += [nn.SiLU(), nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(8, c), nn.SiLU(),
                    nn.ConvTranspose2d(c, c_next, 4, stride=2, padding=1)]
        dec += [nn.SiLU(), nn.Conv2d(chans[0], 3, 3, padding=1)]
        self.dec = nn.Sequential(*dec)

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        b, t = frames.shape[:2]
        f = latent_frames(t)
        h = self.enc(frames.flatten(0, 1) * 2 - 1)
        h = h.unflatten(0, (b, t))
        first = self.first_in(h[:, 0])
        out = [first[:, :, None]]
        if f > 1:
            groups = h[:, 1:].unflatten(1, (f - 1, 4)).flatten(2, 3)  # (B, f-1, 4*C, s, s)
            g = self.group_in(groups.flatten(0, 1)).unflatten(0, (b, f - 1))
            out.append(g.transpose(1, 2))
        return torch.cat(out, dim=2)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        b, _, f = z.shape[:3]
        feats = [self.first_out(z[:, :, 0])[:, None]]
        if f > 1:
            g = self.group_out(z[:, :, 1:].transpose(1, 2).flatten(0, 1))  # (B*(f-1), 4*C, s, s)
            g = g.unflatten(1, (4, -1)).unflatten(0, (b, f - 1)).flatten(1, 2)  # (B, 4(f-1), C, s, s)
            feats.append(g)
        h = torch.cat(feats, dim=1)
        t = h.shape[1]
        x = self.dec(h.flatten(0, 1)).unflatten(0, (b, t))
        return torch.sigmoid(x)


# ---- the DiT -----------------------------------------------------------------------------------
def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    args = (t.float() * 1000.0)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=1)


def _modulate(x, shift, scale):
    return x * (1 + scale[:, None]) + shift[:, None]


class Block(nn.Module):
    """A DiT block: adaLN-zero conditioning, RoPE self-attention over all tokens, an MLP."""

    def __init__(self, cfg: VTDiTConfig):
        super().__init__()
        d = cfg.dim
        self.heads = cfg.heads
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.q_norm = nn.RMSNorm(cfg.head_dim, eps=1e-6)
        self.k_norm = nn.RMSNorm(cfg.head_dim, eps=1e-6)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        hidden = int(d * cfg.mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(d, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, d))
        self.ada = nn.Linear(d, 6 * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
        s1, g1, a1, s2, g2, a2 = self.ada(F.silu(c)).chunk(6, dim=1)
        h = _modulate(self.norm1(x), s1, g1)
        q, k, v = self.qkv(h).unflatten(-1, (3, self.heads, -1)).permute(2, 0, 3, 1, 4)
        q = apply_rope(self.q_norm(q), angles)
        k = apply_rope(self.k_norm(k), angles)
        h = F.scaled_dot_product_attention(q, k, v)  # bidirectional: no mask
        x = x + a1[:, None] * self.proj(h.transpose(1, 2).flatten(2))
        x = x + a2[:, None] * self.mlp(_modulate(self.norm2(x), s2, g2))
        return x


class JointDiT(nn.Module):
    """Velocity field u_ψ over [X^v; X^f] given the shared time t and the instruction."""

    def __init__(self, cfg: VTDiTConfig):
        super().__init__()
        self.cfg = cfg
        d, p, c = cfg.dim, cfg.patch, cfg.latent_channels
        self.patch_in = nn.Linear(c * p * p, d)
        self.tactile_in = nn.Sequential(nn.Linear(TACTILE_DIM, cfg.tactile_hidden), nn.SiLU(),
                                        nn.Linear(cfg.tactile_hidden, d))  # T_η
        self.modality = nn.Parameter(torch.zeros(2, d))  # video, tactile
        self.clean = nn.Parameter(torch.zeros(d))  # marks the unnoised anchor tokens
        self.time = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.task = nn.EmbeddingBag(cfg.task_buckets, d, mode="mean")
        nn.init.normal_(self.task.weight, std=0.02)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm_out = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ada_out = nn.Linear(d, 2 * d)
        self.video_out = nn.Linear(d, c * p * p)
        self.tactile_out = nn.Linear(d, TACTILE_DIM)  # H_η
        for lin in (self.ada_out, self.video_out, self.tactile_out):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        self._angles: dict[int, torch.Tensor] = {}

    def patchify(self, z: torch.Tensor) -> torch.Tensor:
        """(B, C, f, s, s) → (B, f·(s/p)², C·p·p), time-major then rows then columns."""
        p = self.cfg.patch
        b, c, f, s, _ = z.shape
        z = z.reshape(b, c, f, s // p, p, s // p, p).permute(0, 2, 3, 5, 1, 4, 6)
        return z.reshape(b, f * (s // p) ** 2, c * p * p)

    def unpatchify(self, x: torch.Tensor, f: int) -> torch.Tensor:
        p, c, g = self.cfg.patch, self.cfg.latent_channels, self.cfg.latent_side // self.cfg.patch
        b = x.shape[0]
        x = x.reshape(b, f, g, g, c, p, p).permute(0, 4, 1, 2, 5, 3, 6)
        return x.reshape(b, c, f, g * p, g * p)

    def angles(self, num_frames: int) -> torch.Tensor:
        if num_frames not in self._angles:
            grid = self.cfg.latent_side // self.cfg.patch
            self._angles[num_frames] = rope_angles(num_frames, grid, self.cfg.head_dim, self.cfg.rope_theta)
        return self._angles[num_frames]

    def condition(self, t: torch.Tensor, tasks: list[str]) -> torch.Tensor:
        ids = [task_ids(s, self.cfg.task_buckets) for s in tasks]
        offsets = torch.as_tensor([0] + [len(i) for i in ids[:-1]]).cumsum(0)
        flat = torch.as_tensor([j for i in ids for j in i])
        dev = self.task.weight.device
        return self.time(timestep_embedding(t, self.cfg.dim)) + self.task(flat.to(dev), offsets.to(dev))

    def forward(self, z: torch.Tensor, tactile: torch.Tensor, t: torch.Tensor, c: torch.Tensor):
        """z (B, C, f, s, s) and tactile (B, T, 12) at time t (B,) → velocities of the same shapes."""
        f, num = z.shape[2], tactile.shape[1]
        xv = self.patch_in(self.patchify(z)) + self.modality[0]
        xf = self.tactile_in(tactile) + self.modality[1]
        n0 = self.cfg.tokens_per_latent_frame
        anchor = torch.zeros(xv.shape[1] + num, 1, device=z.device)
        anchor[:n0] = 1
        anchor[xv.shape[1]] = 1
        x = torch.cat([xv, xf], dim=1) + anchor * self.clean
        angles = self.angles(num).to(z.device)
        for blk in self.blocks:
            x = blk(x, c, angles)
        shift, scale = self.ada_out(F.silu(c)).chunk(2, dim=1)
        x = _modulate(self.norm_out(x), shift, scale)
        nv = xv.shape[1]
        return self.unpatchify(self.video_out(x[:, :nv]), f), self.tactile_out(x[:, nv:])


class VTDiT(nn.Module):
    """Autoencoder + joint DiT + the fixed normalizations of latents and tactile readings."""

    def __init__(self, cfg: VTDiTConfig):
        super().__init__()
        self.cfg = cfg
        self.ae = VideoAE(cfg)
        self.dit = JointDiT(cfg)
        self.register_buffer("tactile_mean", torch.zeros(TACTILE_DIM))
        self.register_buffer("tactile_std", torch.ones(TACTILE_DIM))
        self.register_buffer("latent_mean", torch.zeros(cfg.latent_channels))
        self.register_buffer("latent_std", torch.ones(cfg.latent_channels))

    # normalized spaces: the flow runs on standardized latents and standardized tactile readings
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        z = self.ae.encode(frames)
        return (z - self.latent_mean[None, :, None, None, None]) / self.latent_std[None, :, None, None, None]

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        z = z * self.latent_std[None, :, None, None, None] + self.latent_mean[None, :, None, None, None]
        return self.ae.decode(z)

    def norm_tactile(self, f: torch.Tensor) -> torch.Tensor:
        return (f - self.tactile_mean) / self.tactile_std

    def denorm_tactile(self, f: torch.Tensor) -> torch.Tensor:
        return f * self.tactile_std + self.tactile_mean

    def flow_loss(self, frames: torch.Tensor, tactile: torch.Tensor, tasks: list[str],
                  gen: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        """Joint flow-matching loss on a batch of windows (frames in [0, 1], raw tactile)."""
        with torch.no_grad():
            z1 = self.encode(frames)
        f1 = self.norm_tactile(tactile)
        b = z1.shape[0]
        dev = z1.device
        t = torch.rand(b, generator=gen, device=dev)
        z0 = torch.randn(z1.shape, generator=gen, device=dev)
        f0 = torch.randn(f1.shape, generator=gen, device=dev)
        tv = t[:, None, None, None, None]
        zt = tv * z1 + (1 - tv) * z0
        ft = t[:, None, None] * f1 + (1 - t[:, None, None]) * f0
        zt[:, :, 0] = z1[:, :, 0]  # the anchor image's latent frame stays clean
        ft[:, 0] = f1[:, 0]  # F_0 stays unnoised
        uv, uf = self.dit(zt, ft, t, self.dit.condition(t, tasks))
        lv = F.mse_loss(uv[:, :, 1:], (z1 - z0)[:, :, 1:])
        lf = F.mse_loss(uf[:, 1:], (f1 - f0)[:, 1:])
        loss = lv + self.cfg.lambda_f * lf
        return loss, {"loss": loss.item(), "video": lv.item(), "tactile": lf.item()}

    @torch.no_grad()
    def sample(self, image: torch.Tensor, tactile0: torch.Tensor, task: str, seeds: list[int], num_frames: int,
               steps: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """K candidates from one anchor: image (3, S, S) in [0, 1], F_0 (12,) → frames (K, T, 3, S, S), F (K, T, 12).

        Every seed draws its own noise from its own generator, so a candidate depends only on
        (anchor, seed, checkpoint); all seeds are integrated together in one batch.
        """
        cfg = self.cfg
        steps = steps or cfg.sample_steps
        f = latent_frames(num_frames)
        dev = image.device
        k = len(seeds)
        s = cfg.latent_side
        zs, fs = [], []
        for seed in seeds:
            g = torch.Generator(device="cpu").manual_seed(int(seed))
            zs.append(torch.randn((cfg.latent_channels, f, s, s), generator=g))
            fs.append(torch.randn((num_frames, TACTILE_DIM), generator=g))
        z = torch.stack(zs).to(dev)
        ft = torch.stack(fs).to(dev)
        anchor_z = self.encode(image[None, None])[:, :, 0]  # (1, C, s, s)
        f_anchor = self.norm_tactile(tactile0)
        c_task = self.dit.task(torch.as_tensor(task_ids(task, cfg.task_buckets), device=dev)[None])
        for i in range(steps):
            t = torch.full((k,), i / steps, device=dev)
            z[:, :, 0] = anchor_z
            ft[:, 0] = f_anchor
            c = self.dit.time(timestep_embedding(t, cfg.dim)) + c_task
            uv, uf = self.dit(z, ft, t, c)
            z = z + uv / steps
            ft = ft + uf / steps
        z[:, :, 0] = anchor_z
        ft[:, 0] = f_anchor
        return self.decode(z), self.denorm_tactile(ft)


# ---- checkpoints -------------------------------------------------------------------------------
def save_checkpoint(model: VTDiT, path: Path, training: dict | None = None) -> Path:
    """Write ``path/model.safetensors`` and ``path/config.json``; ``path`` must not exist."""
    from tacodata.models import checkpoint

    cfg = asdict(model.cfg)
    cfg["ae_channels"] = list(cfg["ae_channels"])
    return checkpoint.save(model, cfg, path, fmt=FORMAT, version=VERSION, training=training)


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> tuple[VTDiT, dict]:
    """(model in eval mode, config.json document). Safetensors only: nothing is unpickled."""
    from tacodata.models import checkpoint

    path = Path(path)
    doc = checkpoint.read_doc(path, fmt=FORMAT, version=VERSION, kind="a vtdit", command="tacodata vtdit train")
    model = VTDiT(VTDiTConfig.from_dict(doc["config"], str(path / CONFIG)))
    checkpoint.load_weights(model, path)
    return model.to(device).eval(), doc

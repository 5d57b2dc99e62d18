"""The ``taco`` policy: a flow-matching action expert conditioned through adaRMSNorm (paper §3.3).

Layout (parameter names matter: knowledge insulation freezes exactly ``model.trunk``):

- ``model.trunk``: the image trunk, a 4-layer CNN with spatial softmax on 64 px per camera, and the
  prefix MLP that fuses the keypoints with the state (and the frame fraction) into z_t. It stands
  in for the paper's VLM and is frozen after the warm start.
- ``model.tactile_encoder``: c_f from the last ``tactile_history`` tactile frames.
- ``model.sigma_embed``: c_sigma; ``model.label_embed``: c_y for y = 0, 1 and the learned null label.
- ``model.expert``: the action expert, residual MLP blocks whose adaRMSNorm modulation (the
  adaptation layers, ``*.ada``) reads c = c_sigma + lambda_f c_f + lambda_y c_y(y~).

Training minimises || u(x_sigma, sigma | z, c) - (eps - a) ||^2 with x_sigma = sigma eps + (1 - sigma) a;
inference integrates u_null + w (u_1 - u_null) from sigma = 1 (noise) to 0 (actions).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

import tacodata.dataset as td
from tacodata.policy.configuration_taco import LABEL_KEY, PRESS_KEY, STATE_KEY, TACTILE_KEY, TacoConfig

NULL_LABEL = 2  # index of the learned null label in the label embedding (0: y = 0, 1: y = 1)
Z_ACTION = 2                       # the press axis in tacodata's action (delta x, y, z, rx, ry, rz, grip)
FRACTION_KEY = "frame_fraction"  # optional batch key: frame index / episode length, shape (B,)


def episode_clock(ds) -> tuple[np.ndarray, np.ndarray]:
    """(first frame, length) of every episode of ``ds`` on its task's clock, for the frame fraction
    (frame index + first frame) / length. A real episode starts at 0 of its own length; an
    imagined correction (sidecar ``anchor_frame`` >= 0) continues its parent episode from the
    anchor, so its frame j is the parent's frame anchor + j of the parent's length (sidecar
    ``parent_length``, else the median length of the dataset's other episodes)."""
    n = int(ds.num_episodes)
    lengths = np.asarray(ds.lengths, dtype=np.int64).reshape(-1)
    first, denom = np.zeros(n, np.int64), lengths.copy()
    side = ds.episodes_sidecar
    cols = side.column_names if side is not None else []
    if n and "anchor_frame" in cols:
        anchor = np.array([-1 if a is None else int(a) for a in side["anchor_frame"].to_pylist()], np.int64)
        imagined = anchor >= 0
        if imagined.any():
            plen = (np.array([-1 if v is None else int(v) for v in side["parent_length"].to_pylist()], np.int64)
                    if "parent_length" in cols else np.full(n, -1, np.int64))
            real = lengths[~imagined]
            fallback = int(np.median(real)) if len(real) else int(np.max(anchor[imagined] + lengths[imagined]))
            first[imagined] = anchor[imagined]
            denom[imagined] = np.where(plen[imagined] > 0, plen[imagined], fallback)
            denom[imagined] = np.maximum(denom[imagined], first[imagined] + 1)
    return first, np.maximum(denom, 1)


class SpatialSoftmax(nn.Module):
    """Feature map (B, C, H, W) → expected (x, y) of each channel's softmax, (B, 2C)."""

    def __init__(self, height: int, width: int):
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], dim=1), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        b, c = x.shape[:2]
        att = torch.softmax(x.flatten(2), dim=-1)            # (B, C, HW)
        return (att @ self.grid).reshape(b, 2 * c)          # (B, 2C)


class Trunk(nn.Module):
    """Cameras + state (+ frame fraction) → prefix z (B, prefix_dim)."""

    def __init__(self, cfg: TacoConfig, n_cameras: int, state_dim: int):
        super().__init__()
        c = cfg.cnn_channels
        self.cnn = nn.Sequential(
            nn.Conv2d(3, c[0], 5, stride=2, padding=2), nn.GroupNorm(4, c[0]), nn.SiLU(),
            nn.Conv2d(c[0], c[1], 3, stride=2, padding=1), nn.GroupNorm(4, c[1]), nn.SiLU(),
            nn.Conv2d(c[1], c[2], 3, padding=1), nn.GroupNorm(4, c[2]), nn.SiLU(),
            nn.Conv2d(c[2], c[3], 3, padding=1),
        )
        side = cfg.image_size // 4
        self.keypoints = SpatialSoftmax(side, side)
        in_dim = n_cameras * 2 * c[3] + state_dim + (1 if cfg.use_time else 0)
        self.prefix = nn.Sequential(nn.Linear(in_dim, cfg.prefix_dim), nn.SiLU(),
                                    nn.Linear(cfg.prefix_dim, cfg.prefix_dim))

    def forward(self, images: list[Tensor], state: Tensor, fraction: Tensor | None) -> Tensor:
        feats = [self.keypoints(self.cnn(img)) for img in images]
        parts = [*feats, state] + ([fraction[:, None]] if fraction is not None else [])
        return self.prefix(torch.cat(parts, dim=-1))


class AdaRMSNorm(nn.Module):
    """RMS-normalise h, then scale and shift it by projections of the condition c (zero-init:
    the block starts as the identity); ``gated`` also returns a gate for the residual."""

    def __init__(self, dim: int, cond_dim: int, gated: bool = True):
        super().__init__()
        self.n = 3 if gated else 2
        self.ada = nn.Linear(cond_dim, self.n * dim)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor | None]:
        mods = self.ada(F.silu(c)).chunk(self.n, dim=-1)
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + 1e-6)
        out = h * (1 + mods[1]) + mods[0]
        return out, (mods[2] if self.n == 3 else None)


class ExpertBlock(nn.Module):
    def __init__(self, dim: int, cond_dim: int):
        super().__init__()
        self.norm = AdaRMSNorm(dim, cond_dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, h: Tensor, c: Tensor) -> Tensor:
        x, gate = self.norm(h, c)
        return h + (1 + gate) * self.mlp(x)


class ActionExpert(nn.Module):
    """(x_sigma chunk, prefix z, condition c) → velocity u, the chunk's shape."""

    def __init__(self, cfg: TacoConfig, action_dim: int):
        super().__init__()
        self.chunk, self.action_dim = cfg.chunk_size, action_dim
        flat = cfg.chunk_size * action_dim
        self.inp = nn.Linear(flat + cfg.prefix_dim + (cfg.cond_dim if cfg.tactile_to_expert else 0), cfg.expert_dim)
        self.blocks = nn.ModuleList(ExpertBlock(cfg.expert_dim, cfg.cond_dim) for _ in range(cfg.expert_blocks))
        self.final_norm = AdaRMSNorm(cfg.expert_dim, cfg.cond_dim, gated=False)
        self.out = nn.Linear(cfg.expert_dim, flat)

    def forward(self, x: Tensor, z: Tensor, c: Tensor, f: Tensor | None = None) -> Tensor:
        """``f``: the tactile features as an input too (``tactile_to_expert``)."""
        h = self.inp(torch.cat([x.flatten(1), z] + ([f] if f is not None else []), dim=-1))
        for blk in self.blocks:
            h = blk(h, c)
        h, _ = self.final_norm(h, c)
        return self.out(h).view(-1, self.chunk, self.action_dim)


def sinusoidal(sigma: Tensor, dim: int) -> Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=sigma.device, dtype=sigma.dtype) / half)
    ang = sigma[:, None] * 1000.0 * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class TacoModel(nn.Module):
    def __init__(self, cfg: TacoConfig, n_cameras: int, state_dim: int, tactile_dim: int, action_dim: int):
        super().__init__()
        self.cfg = cfg
        self.trunk = Trunk(cfg, n_cameras, state_dim)
        hist = cfg.tactile_history * tactile_dim
        self.tactile_encoder = nn.Sequential(nn.Linear(hist, 128), nn.SiLU(), nn.Linear(128, cfg.cond_dim))
        self.sigma_embed = nn.Sequential(nn.Linear(64, cfg.cond_dim), nn.SiLU(), nn.Linear(cfg.cond_dim, cfg.cond_dim))
        self.label_embed = nn.Embedding(3, cfg.cond_dim)
        self.expert = ActionExpert(cfg, action_dim)

    def condition(self, sigma: Tensor, cf: Tensor | None, label: Tensor | None) -> Tensor:
        """c = c_sigma + lambda_f c_f + lambda_y c_y(y~); a term is left out when its input is off."""
        c = self.sigma_embed(sinusoidal(sigma, 64))
        if cf is not None:
            c = c + self.cfg.lambda_f * cf
        if label is not None:
            c = c + self.cfg.lambda_y * self.label_embed(label)
        return c

    def tactile_features(self, tactile: Tensor | None, tactile_keep: Tensor | None = None) -> Tensor | None:
        """c_f of the tactile history; ``tactile_keep``: a (B,) 0/1 mask, c_f of the zeros left out
        (tactile dropout). None without tactile."""
        if tactile is None:
            return None
        cf = self.tactile_encoder(tactile.flatten(1))
        return cf * tactile_keep[:, None] if tactile_keep is not None else cf

    def velocity(self, x: Tensor, sigma: Tensor, z: Tensor, tactile: Tensor | None, label: Tensor | None,
                 tactile_keep: Tensor | None = None) -> Tensor:
        cf = self.tactile_features(tactile, tactile_keep)
        # tactile_to_expert requires use_tactile (TacoConfig), so cf is there whenever it is on
        return self.expert(x, z, self.condition(sigma, cf, label), cf if self.cfg.tactile_to_expert else None)


class TacoPolicy(PreTrainedPolicy):
    """lerobot policy wrapper: batches in lerobot's format (normalised by the preprocessor)."""

    config_class = TacoConfig
    name = "taco"

    def __init__(self, config: TacoConfig, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.camera_keys = sorted(k for k in config.image_features)
        state_dim = config.input_features[STATE_KEY].shape[-1]
        tac = config.input_features.get(TACTILE_KEY)
        tactile_dim = tac.shape[-1] if tac is not None else 12
        action_dim = config.action_feature.shape[-1]
        self.model = TacoModel(config, len(self.camera_keys), state_dim, tactile_dim, action_dim)
        self._tables_from(dataset_meta)
        if config.freeze_trunk:
            self.freeze_trunk()
        self.generator: torch.Generator | None = None   # inference noise (None: torch's global RNG)
        self._ema: dict[str, Tensor] | None = None       # the weight average (config.ema_power)
        self._ema_steps = 0
        self.reset()

    # ---- dataset-derived lookups (lerobot-train drops the label column before forward) -------
    def _tables_from(self, meta) -> None:
        """lerobot 0.6.1's preprocessor (``batch_to_transition``) drops every batch key but
        ``observation.*``, ``action``, ``*_is_pad`` and a fixed list that includes ``index``,
        ``episode_index`` and ``timestamp``. So the policy reads the ``advantage`` column and the
        episode lengths once from the dataset it is built for, and looks them up by those keys."""
        self._label_by_index = None
        self._length_by_episode = None
        self._first_by_episode = None
        self._fps = None
        if meta is None or getattr(meta, "root", None) is None:
            return
        ds = td.open(meta.root)
        self._fps = float(ds.fps)
        lengths = np.zeros(int(ds.episode_index.max()) + 1 if ds.num_episodes else 0, dtype=np.int64)
        firsts = np.zeros_like(lengths)
        firsts[ds.episode_index], lengths[ds.episode_index] = episode_clock(ds)
        self._length_by_episode = torch.as_tensor(lengths)
        self._first_by_episode = torch.as_tensor(firsts)
        if "advantage" in ds.features:
            idx = ds.column("index").astype(np.int64).reshape(-1)
            y = ds.column("advantage").astype(np.int64).reshape(-1)
            table = np.full(int(idx.max()) + 1 if len(idx) else 0, -1, dtype=np.int64)
            table[idx] = y
            self._label_by_index = torch.as_tensor(table)
        elif self.config.use_advantage:
            raise ValueError(f"taco: {meta.root} has no 'advantage' column; label it (tacodata label) or set "
                             "--policy.use_advantage=false for plain behaviour cloning")

    def _labels(self, batch: dict) -> Tensor:
        if LABEL_KEY in batch:
            y = torch.as_tensor(batch[LABEL_KEY])
        elif "index" in batch and self._label_by_index is not None:
            idx = torch.as_tensor(batch["index"]).long().reshape(-1).cpu()
            y = self._label_by_index[idx]
        else:
            raise ValueError("taco: use_advantage is on but the batch has no 'advantage' label and the policy "
                             "was not built with the dataset's metadata to look it up")
        y = y.reshape(-1).long()
        if (y < 0).any() or (y > 1).any():
            raise ValueError("taco: advantage labels must be 0 or 1")
        return y.to(self._device())

    def _fraction(self, batch: dict, training: bool) -> Tensor | None:
        if not self.config.use_time:
            return None
        if FRACTION_KEY in batch:
            return torch.as_tensor(batch[FRACTION_KEY], dtype=torch.float32, device=self._device()).reshape(-1)
        if training:
            if self._length_by_episode is None or "episode_index" not in batch or "timestamp" not in batch:
                raise ValueError("taco: use_time needs the frame fraction (batch 'frame_fraction', or the "
                                 "dataset's metadata with episode_index and timestamp)")
            ep = torch.as_tensor(batch["episode_index"]).long().reshape(-1).cpu()
            frame = torch.round(torch.as_tensor(batch["timestamp"]).double().reshape(-1).cpu() * self._fps)
            frame = frame + self._first_by_episode[ep].double()
            return (frame / self._length_by_episode[ep].double()).float().to(self._device())
        b = self._batch_size(batch)
        return torch.full((b,), self._step / max(self.config.episode_length, 1), device=self._device())

    # ---- labels no training run has seen --------------------------------------------------------
    @torch.no_grad()
    def settle_unseen_labels(self, seen) -> list[int]:
        """Record the labels in ``seen`` as trained and set the embedding of every label no run has
        trained to the null label's: with an untrained y, the policy is the unconditional one.

        Why: π₀ is trained on demonstrations (y = 1 and the null label), so c_y(0) would keep its
        random N(0, 1) initialisation (norm about 12, as large as c_sigma), and asking π₀ for y = 0,
        or starting post-training on y = 0, would meet an arbitrary condition. Copying the null
        label makes that the unconditional policy. (It did not, by itself, prevent the no-grasp
        collapse of post-training: RESULTS-policy.md, session 5.) Returns the labels copied."""
        trained = sorted({int(v) for v in self.config.labels_trained} | {int(v) for v in seen})
        self.config.labels_trained = trained
        if not self.config.use_advantage or self.config.label_dropout <= 0:
            return []                        # no learned null label to copy
        copied = [v for v in (0, 1) if v not in trained]
        for v in copied:
            self.model.label_embed.weight[v] = self.model.label_embed.weight[NULL_LABEL]
        return copied

    # ---- knowledge insulation -----------------------------------------------------------------
    def freeze_trunk(self) -> None:
        """Knowledge insulation: no gradient, no optimiser state for the image trunk."""
        self.config.freeze_trunk = True
        for p in self.model.trunk.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.config.freeze_trunk:
            self.model.trunk.eval()
        return self

    def get_optim_params(self) -> list:
        live = [p for p in self.parameters() if p.requires_grad]
        if self.config.label_lr is None:
            return live
        label = {id(p) for p in self.model.label_embed.parameters()}
        return [{"params": [p for p in live if id(p) not in label]},
                {"params": [p for p in live if id(p) in label], "lr": self.config.label_lr}]

    # ---- weight average -------------------------------------------------------------------------
    @torch.no_grad()
    def update(self) -> None:
        """Fold the current weights into the moving average (after each optimiser step; lerobot-train
        calls it). Why: with a few demos, the last iterate of a run is a noisy draw (four training
        seeds on the same six demos: 0.335 to 0.735 success). Measured, the average did not narrow
        that and lowered both draws it was tried on, so it is off by default (docs/policy.md)."""
        if self.config.ema_power is None:
            return
        live = {n: p for n, p in self.named_parameters() if p.requires_grad}
        if self._ema is None:
            self._ema = {n: p.detach().clone() for n, p in live.items()}
        decay = min(self.config.ema_max_decay, 1.0 - (1.0 + self._ema_steps) ** -self.config.ema_power)
        for n, p in live.items():
            self._ema[n].lerp_(p.detach(), 1.0 - decay)
        self._ema_steps += 1

    @property
    def has_average(self) -> bool:
        return self._ema is not None

    @torch.no_grad()
    def swap_average(self) -> None:
        """Exchange the live weights and the average (twice: back again); no-op without one."""
        if self._ema is None:
            return
        params = dict(self.named_parameters())
        for n, avg in self._ema.items():
            live = params[n].detach().clone()
            params[n].copy_(avg)
            avg.copy_(live)

    @torch.no_grad()
    def adopt_average(self) -> None:
        """Keep the average as the weights, and drop it (the end of a run)."""
        self.swap_average()
        self._ema, self._ema_steps = None, 0

    def _save_pretrained(self, save_directory, *args, **kwargs) -> None:
        """A checkpoint holds the average (what a run's end adopts), not the last iterate."""
        self.swap_average()
        try:
            super()._save_pretrained(save_directory, *args, **kwargs)
        finally:
            self.swap_average()

    # ---- inputs -------------------------------------------------------------------------------
    def _device(self) -> torch.device:
        return next(self.parameters()).device

    def _batch_size(self, batch: dict) -> int:
        return batch[STATE_KEY].shape[0]

    def _images(self, batch: dict, training: bool) -> list[Tensor]:
        out = []
        size = self.config.image_size
        for key in self.camera_keys:
            img = batch[key]
            if img.ndim == 5:                # (B, T, 3, H, W) from an observation window: last frame
                img = img[:, -1]
            img = img.float()
            if img.shape[-2:] != (size, size):
                img = F.interpolate(img, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
            if training and self.config.augment_shift > 0:
                img = _random_shift(img, self.config.augment_shift)
            out.append((img - 0.5) / 0.25)
        return out

    def _state(self, batch: dict) -> Tensor:
        s = batch[STATE_KEY]
        return (s[:, -1] if s.ndim == 3 else s).float()

    def _tactile(self, batch: dict) -> Tensor | None:
        if not self.config.use_tactile:
            return None
        t = batch[TACTILE_KEY].float()
        h = self.config.tactile_history
        if t.ndim == 2:
            t = t[:, None]
        if t.shape[1] < h:                   # too short a history: repeat the oldest frame (as lerobot pads)
            t = torch.cat([t[:, :1].expand(-1, h - t.shape[1], -1), t], dim=1)
        t = t[:, -h:]
        if self.config.tactile_clip is not None:   # forces far outside the training data's (a jam)
            t = t.clamp(-self.config.tactile_clip, self.config.tactile_clip)
        return t

    def _prefix(self, batch: dict, training: bool) -> Tensor:
        return self.model.trunk(self._images(batch, training), self._state(batch), self._fraction(batch, training))

    # ---- training -----------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        cfg = self.config
        actions = batch["action"].float()
        if actions.ndim == 2:
            actions = actions[:, None]
        b = actions.shape[0]
        dev = actions.device
        z = self._prefix(batch, training=True)
        tactile = self._tactile(batch)
        keep = None
        if tactile is not None:
            if cfg.tactile_noise > 0:
                tactile = tactile + cfg.tactile_noise * torch.randn_like(tactile)
            if cfg.tactile_dropout > 0:
                keep = (torch.rand(b, device=dev) >= cfg.tactile_dropout).float()
        label = None
        if cfg.use_advantage:
            label = self._labels(batch)
            drop = torch.rand(b, device=dev) < cfg.label_dropout
            label = torch.where(drop, torch.full_like(label, NULL_LABEL), label)
        eps = torch.randn_like(actions)
        sigma = torch.rand(b, device=dev)
        x = sigma[:, None, None] * eps + (1 - sigma[:, None, None]) * actions
        u = self.model.velocity(x, sigma, z, tactile, label, keep)
        err = (u - (eps - actions)).pow(2)                    # (B, chunk, A)
        if cfg.contact_z_weight != 1.0:
            err = err * self._contact_z_weights(batch, err)
        err = err.mean(-1)                                     # (B, chunk)
        if "action_is_pad" in batch:
            valid = (~batch["action_is_pad"].bool()).float()
            per = (err * valid).sum(-1) / valid.sum(-1).clamp(min=1)
        else:
            per = err.mean(-1)
        loss = per.mean() if reduction == "mean" else per
        return loss, {"flow_mse": float(per.mean().detach())}

    def _contact_z_weights(self, batch: dict, err: Tensor) -> Tensor:
        """(B, 1, A) loss weights: ``contact_z_weight`` on the z action of the samples whose press
        (``observation.press``, N) is above ``contact_force``, 1 elsewhere."""
        pressing = self._pressing(batch, "contact_z_weight").to(err.device)
        w = torch.ones(err.shape[0], 1, err.shape[-1], device=err.device, dtype=err.dtype)
        w[pressing, :, Z_ACTION] = self.config.contact_z_weight
        return w

    def _pressing(self, batch: dict, needs: str) -> Tensor:
        """(B,) bool: the press (``observation.press``, N) above ``contact_force``. ``needs``: the
        options that read it, for the error when the batch has no press."""
        press = batch.get(PRESS_KEY)
        if press is None:
            raise ValueError(f"taco: no {PRESS_KEY!r} in the batch, which {needs} read; the taco preprocessor "
                             "adds it from the raw tactile (processor_taco.TactilePressStep)")
        return torch.as_tensor(press).reshape(-1) > self.config.contact_force

    # ---- inference ----------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], *, label: int | None = 1,
                             guidance: float | None = None, noise: Tensor | None = None,
                             noise_scale: float | None = None, **_) -> Tensor:
        """A normalised action chunk (B, chunk, A): Euler steps of the guided field from sigma = 1
        to 0. ``label`` 1 with ``guidance`` w (default: the config's) is the CFG policy; label 0 or
        None (the null label) with w = 1 give the conditional policies, for diagnostics. ``noise``
        given is used as it is; drawn, it is scaled by ``noise_scale`` (default: the config's)."""
        cfg = self.config
        w = cfg.guidance if guidance is None else float(guidance)
        z = self._prefix(batch, training=False)
        tactile = self._tactile(batch)
        b, dev = z.shape[0], z.device
        a_dim = self.model.expert.action_dim
        scale = cfg.noise_scale if noise_scale is None else float(noise_scale)
        x = noise if noise is not None else scale * torch.randn(
            b, cfg.chunk_size, a_dim, generator=self.generator, device="cpu").to(dev)
        y = None
        if cfg.use_advantage:
            y = torch.full((b,), NULL_LABEL if label is None else int(label), dtype=torch.long, device=dev)
        guided = cfg.use_advantage and label is not None and w != 1.0
        if guided:
            z2, y2 = torch.cat([z, z]), torch.cat([y, torch.full_like(y, NULL_LABEL)])
            t2 = torch.cat([tactile, tactile]) if tactile is not None else None
        dt = 1.0 / cfg.flow_steps
        for i in range(cfg.flow_steps):
            sigma = torch.full((b,), 1.0 - i * dt, device=dev)
            if guided:
                u = self.model.velocity(torch.cat([x, x]), torch.cat([sigma, sigma]), z2, t2, y2)
                u_cond, u_null = u[:b], u[b:]
                u = u_null + w * (u_cond - u_null)
            else:
                u = self.model.velocity(x, sigma, z, tactile, y)
            x = x - dt * u
        return x

    def reset(self) -> None:
        self._tactile_hist: deque = deque(maxlen=self.config.tactile_history)
        self._queue: deque = deque()
        self._step = 0
        self._since_plan = 0                 # actions taken from the current chunk

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action (B, A), re-planning a chunk every ``n_action_steps`` calls, or after
        ``contact_action_steps`` while the press (``observation.press``) is above ``contact_force``
        in any batch row (a chunk sampled then starts from noise of std ``contact_noise_scale``, if
        set); keeps the tactile history since the last ``reset()`` (the first frame repeated before it)."""
        self.eval()
        if self.config.use_tactile:
            t = batch[TACTILE_KEY]
            t = t[:, -1] if t.ndim == 3 else t
            if not self._tactile_hist:
                for _ in range(self.config.tactile_history):
                    self._tactile_hist.append(t)
            else:
                self._tactile_hist.append(t)
        cfg = self.config
        every = cfg.contact_action_steps
        pressing = None                      # read only where an option needs it
        if every is not None or cfg.contact_noise_scale is not None:
            pressing = bool(self._pressing(batch, "contact_action_steps and contact_noise_scale").any())
        if every is not None and self._queue and self._since_plan >= every and pressing:
            self._queue.clear()              # in contact: a fresh chunk from this frame's touch
        if not self._queue:
            self._since_plan = 0
            batch = dict(batch)
            if cfg.use_tactile:
                batch[TACTILE_KEY] = torch.stack(list(self._tactile_hist), dim=1)
            if pressing and cfg.contact_noise_scale is not None and "noise_scale" not in kwargs:
                kwargs = {**kwargs, "noise_scale": cfg.contact_noise_scale}
            chunk = self.predict_action_chunk(batch, **kwargs)
            self._queue.extend(chunk[:, : cfg.n_action_steps].transpose(0, 1))
        self._step += 1
        self._since_plan += 1
        return self._queue.popleft()


def _random_shift(x: Tensor, pad: int) -> Tensor:
    """Shift each image by up to ``pad`` pixels (replicate padding, one offset per sample)."""
    b, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (b,), device=x.device)
    oy = torch.randint(0, 2 * pad + 1, (b,), device=x.device)
    rows = (oy[:, None] + torch.arange(h, device=x.device)[None])          # (B, H)
    cols = (ox[:, None] + torch.arange(w, device=x.device)[None])          # (B, W)
    bidx = torch.arange(b, device=x.device)[:, None, None]
    return padded.permute(0, 2, 3, 1)[bidx, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)

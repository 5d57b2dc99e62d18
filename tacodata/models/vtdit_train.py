"""Training the vtdit generator on sliding windows of T frames from a dataset's demonstrations.

Two phases, as with a pretrained video VAE under a DiT: first the autoencoder learns to
reconstruct clips (the first frame plus one group of four), then it is frozen, its latents are
standardized per channel, and the joint DiT learns the flow. Demonstration episodes are split
into train and held-out episodes; the held-out windows give the tactile NRMSE of samples
(per-channel RMSE over fixed training-set standard deviations, the paper's Table 2 metric).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from tacodata.errors import TacoError
from tacodata.models import generator_data as gd
from tacodata.models.generator_data import windows
from tacodata.models.vtdit import VTDiT, VTDiTConfig, save_checkpoint


@dataclass
class TrainOptions:
    steps: int = 400  # DiT steps
    ae_steps: int = 300  # autoencoder steps
    batch_size: int = 8
    lr: float = 5e-4
    ae_lr: float = 2e-3
    seed: int = 0
    val_fraction: float = 0.2  # share of demonstration episodes held out (0: none)
    stride: int = 1  # between window starts
    device: str | None = None
    threads: int | None = None  # torch CPU threads while training (None: torch's default)


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """(L, H, W, 3) uint8 → (L, size, size, 3) uint8 (area filter when shrinking)."""
    return gd.resize_frames(frames, size, size)


def batch(episodes: list[dict], wins: list[tuple[int, int]], length: int, device) -> tuple:
    frames = np.stack([episodes[i]["frames"][s:s + length] for i, s in wins])
    tac = np.stack([episodes[i]["tactile"][s:s + length] for i, s in wins])
    fr = torch.as_tensor(frames, device=device).permute(0, 1, 4, 2, 3).float() / 255.0
    return fr, torch.as_tensor(tac, device=device), [episodes[i]["task"] for i, _ in wins]


def _lr(step: int, total: int, peak: float) -> float:
    warm = max(1, total // 20)
    if step < warm:
        return peak * (step + 1) / warm
    return peak * 0.5 * (1 + np.cos(np.pi * (step - warm) / max(1, total - warm)))


def tactile_nrmse(model: VTDiT, episodes: list[dict], wins: list[tuple[int, int]], length: int,
                  std: np.ndarray, seed: int = 0) -> dict:
    """NRMSE of sampled tactile vs the real readings of each window (frames 1..T−1), and the
    same for holding F_0 constant (a baseline any useful generator should beat)."""
    dev = next(model.parameters()).device
    errs, hold = [], []
    for k, (i, s) in enumerate(wins):
        frames, tac, tasks = batch(episodes, [(i, s)], length, dev)
        _, pred = model.sample(frames[0, 0], tac[0, 0], tasks[0], [seed + k], length)
        real = tac[0, 1:].cpu().numpy()
        errs.append((pred[0, 1:].cpu().numpy() - real) ** 2)
        hold.append((real[:1] - real) ** 2)
    per_channel = lambda e: np.sqrt(np.concatenate(e).mean(axis=0)) / std  # noqa: E731
    return {"nrmse": float(per_channel(errs).mean()), "nrmse_hold_f0": float(per_channel(hold).mean()),
            "windows": len(wins)}


def train(ds, out: Path, cfg: VTDiTConfig, opts: TrainOptions,
          on_step: Callable[[str, int, int, dict], None] | None = None) -> tuple[Path, dict, VTDiT]:
    """Train on ``ds``'s demonstrations and write a checkpoint to ``out``: (path, record, model in eval mode)."""
    with gd.torch_threads(opts.threads):
        return _train(ds, out, cfg, opts, on_step)


def _train(ds, out, cfg, opts, on_step):
    out = Path(out)
    gd.check_run("vtdit", out, opts.val_fraction)
    if opts.steps < 1 or opts.ae_steps < 0 or opts.batch_size < 1 or opts.stride < 1:
        raise TacoError("vtdit train: steps and batch size must be positive, ae-steps not negative, stride >= 1")
    camera = gd.resolve_camera(ds, cfg)
    device = torch.device(opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    length = cfg.horizon + 1
    rng, train_eps, val_eps = gd.split_demos(ds, opts.val_fraction, opts.seed)

    t0 = time.perf_counter()
    tick = (lambda: on_step("load", 0, 0, {})) if on_step else None
    size = cfg.image_size
    train_data = gd.load_episodes(ds, train_eps, size, size, camera, tick)
    val_data = gd.load_episodes(ds, val_eps, size, size, camera, tick)
    train_wins = gd.train_windows(ds, train_data, length, opts.stride)
    val_wins = windows(val_data, length, max(1, cfg.horizon))

    torch.manual_seed(opts.seed)
    gen = torch.Generator(device=device).manual_seed(opts.seed)
    model = VTDiT(cfg).to(device)
    t_mean, t_std = gd.tactile_norm(train_data)
    model.tactile_mean.copy_(torch.as_tensor(t_mean))
    model.tactile_std.copy_(torch.as_tensor(t_std))

    # phase 1: the autoencoder, on clips of five frames (first frame + one group of four)
    clip_wins = windows(train_data, 5)
    ae_opt = torch.optim.AdamW(model.ae.parameters(), lr=opts.ae_lr, weight_decay=0.0)
    ae_hist = []
    model.train()
    for step in range(opts.ae_steps):
        pick = rng.integers(len(clip_wins), size=opts.batch_size)
        frames, _, _ = batch(train_data, [clip_wins[j] for j in pick], 5, device)
        for g in ae_opt.param_groups:
            g["lr"] = _lr(step, opts.ae_steps, opts.ae_lr)
        rec = model.ae.decode(model.ae.encode(frames))
        loss = torch.nn.functional.mse_loss(rec, frames) + 0.5 * (rec - frames).abs().mean()
        ae_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.ae.parameters(), 1.0)
        ae_opt.step()
        ae_hist.append(loss.item())
        if on_step:
            on_step("autoencoder", step + 1, opts.ae_steps, {"loss": ae_hist[-1]})
    model.ae.requires_grad_(False)
    model.ae.eval()
    with torch.no_grad():
        pick = rng.integers(len(clip_wins), size=min(len(clip_wins), 64))
        frames, _, _ = batch(train_data, [clip_wins[j] for j in pick], 5, device)
        z = model.ae.encode(frames)
        model.latent_mean.copy_(z.mean(dim=(0, 2, 3, 4)))
        model.latent_std.copy_(z.std(dim=(0, 2, 3, 4)).clamp_min(1e-3))
        recon_psnr = float(-10 * torch.log10(torch.nn.functional.mse_loss(model.ae.decode(z), frames)))

    # phase 2: the joint DiT on windows of T frames
    opt = torch.optim.AdamW(model.dit.parameters(), lr=opts.lr, weight_decay=0.01)
    hist = []
    model.dit.train()
    for step in range(opts.steps):
        pick = rng.integers(len(train_wins), size=opts.batch_size)
        frames, tac, tasks = batch(train_data, [train_wins[j] for j in pick], length, device)
        for g in opt.param_groups:
            g["lr"] = _lr(step, opts.steps, opts.lr)
        loss, parts = model.flow_loss(frames, tac, tasks, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.dit.parameters(), 1.0)
        opt.step()
        hist.append(parts)
        if on_step:
            on_step("dit", step + 1, opts.steps, parts)
    model.eval()
    seconds = time.perf_counter() - t0
    evaluation = tactile_nrmse(model, val_data, val_wins[:32], length, t_std, opts.seed) if val_wins else None

    def smooth(xs):
        k = max(1, len(xs) // 10)
        return float(np.mean(xs[:k])), float(np.mean(xs[-k:]))

    first, last = smooth([h["loss"] for h in hist])
    record = {
        "dataset": str(ds.root), "dataset_id": (ds.lineage or {}).get("id"), "camera": camera,
        "train_episodes": train_eps, "val_episodes": val_eps, "train_windows": len(train_wins),
        "val_windows": len(val_wins), "options": asdict(opts), "device": str(device), "seconds": seconds,
        "ae_loss_first_last": smooth(ae_hist) if ae_hist else None, "ae_psnr_db": recon_psnr,
        "loss_first_last": [first, last], "history": hist[:: max(1, len(hist) // 200)],
        "tactile_mean": t_mean.tolist(), "tactile_std": t_std.tolist(), "heldout": evaluation,
    }
    return save_checkpoint(model, out, record), record, model

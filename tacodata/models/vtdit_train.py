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
    import cv2

    if frames.shape[1:3] == (size, size):
        return frames
    interp = cv2.INTER_AREA if frames.shape[1] > size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (size, size), interpolation=interp) for f in frames])


def demo_episodes(ds) -> list[int]:
    side = ds.episodes_sidecar
    eps = [int(e) for e, s in zip(side["episode_index"].to_pylist(), side["source"].to_pylist(), strict=True)
           if s == "demo"]
    if not eps:
        raise TacoError(f"{ds.root}: no demonstration episodes (source 'demo' in the episodes sidecar) to train on")
    return eps


def load_episodes(ds, episodes: list[int], size: int, camera: str | None, progress=None) -> list[dict]:
    """Frames (resized) and tactile readings of each episode, with its task."""
    if "observation.tactile" not in ds.features:
        raise TacoError(f"{ds.root}: no 'observation.tactile' feature")
    tactile = ds.column("observation.tactile").astype(np.float32)
    out = []
    for ep in episodes:
        frames = resize_frames(ds.frames(ep, camera), size)
        out.append({"episode": ep, "frames": frames, "tactile": tactile[ds.episode_slice(ep)],
                    "task": ds.episode_task(ep)})
        if progress:
            progress()
    return out


def windows(episodes: list[dict], length: int, stride: int = 1) -> list[tuple[int, int]]:
    """(episode position, start) of every window of ``length`` frames."""
    return [(i, s) for i, e in enumerate(episodes) for s in range(0, len(e["frames"]) - length + 1, stride)]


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
    before = torch.get_num_threads()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    try:
        return _train(ds, out, cfg, opts, on_step)
    finally:
        torch.set_num_threads(before)


def _train(ds, out, cfg, opts, on_step):
    out = Path(out)
    if out.exists():
        raise TacoError(f"{out}: already exists (choose a new checkpoint path)")
    if opts.steps < 1 or opts.ae_steps < 0 or opts.batch_size < 1 or opts.stride < 1:
        raise TacoError("vtdit train: steps and batch size must be positive, ae-steps not negative, stride >= 1")
    if not 0 <= opts.val_fraction < 1:
        raise TacoError(f"vtdit train: val fraction must be in [0, 1), got {opts.val_fraction}")
    camera = cfg.camera or (ds.camera_keys[0] if ds.camera_keys else None)
    if camera is None or camera not in ds.camera_keys:
        raise TacoError(f"{ds.root}: camera {camera!r} not in the dataset (cameras: {ds.camera_keys})")
    cfg.camera = camera
    device = torch.device(opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    length = cfg.horizon + 1
    demos = demo_episodes(ds)
    rng = np.random.default_rng(opts.seed)
    n_val = int(round(len(demos) * opts.val_fraction)) if len(demos) > 1 else 0
    val_eps = sorted(int(e) for e in rng.choice(demos, n_val, replace=False)) if n_val else []
    train_eps = [e for e in demos if e not in val_eps]

    t0 = time.perf_counter()
    tick = (lambda: on_step("load", 0, 0, {})) if on_step else None
    train_data = load_episodes(ds, train_eps, cfg.image_size, camera, tick)
    val_data = load_episodes(ds, val_eps, cfg.image_size, camera, tick)
    train_wins = windows(train_data, length, opts.stride)
    if not train_wins:
        longest = max(len(e["frames"]) for e in train_data)
        raise TacoError(f"{ds.root}: no training window of T = {length} frames (longest demo episode has {longest}); "
                        f"use a shorter --horizon")
    val_wins = windows(val_data, length, max(1, cfg.horizon))

    torch.manual_seed(opts.seed)
    gen = torch.Generator(device=device).manual_seed(opts.seed)
    model = VTDiT(cfg).to(device)
    all_tac = np.concatenate([e["tactile"] for e in train_data])
    t_mean, t_std = all_tac.mean(axis=0), np.maximum(all_tac.std(axis=0), 1e-2)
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

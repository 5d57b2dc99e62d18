"""Training the IDVM on an annotated dataset (the ``action`` and ``progress`` columns).

The split is by episode (frames of one episode never straddle it), stratified by outcome so the
held-out set has successes and failures. Normalization statistics come from the training frames.
The weights with the lowest validation loss (checked once per epoch) are the ones saved.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tacodata.errors import BadParameter, TacoError


@dataclass
class TrainOptions:
    epochs: int | None = 20
    steps: int | None = None  # overrides epochs
    batch_size: int = 64
    image_size: int = 64
    seed: int = 0
    backbone: str = "cnn"
    frames: int = 1  # 2: the model also sees the next frame (I_t, I_t+1)
    tune_blocks: int = 0  # dinov2: fine-tune the last N blocks (0: frozen)
    use_tactile: bool = True
    val_fraction: float = 0.2
    lr: float = 1e-3
    weight_decay: float = 1e-4
    augment: int = 4  # random shift in pixels (0: none)
    camera: str | None = None
    device: str | None = None
    threads: int | None = None  # torch CPU threads (None: torch's default)


def split_episodes(outcomes: list[str], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """(train, val) episode indices, stratified by outcome; every outcome with ≥ 2 episodes gets
    at least one held-out episode when val_fraction > 0."""
    if not 0 <= val_fraction < 1:
        raise BadParameter("val_fraction", f"must be in [0, 1), got {val_fraction}")
    rng = np.random.default_rng(seed)
    train, val = [], []
    for outcome in sorted(set(outcomes)):
        eps = [i for i, o in enumerate(outcomes) if o == outcome]
        rng.shuffle(eps)
        k = int(round(val_fraction * len(eps)))
        if val_fraction > 0 and len(eps) >= 2:
            k = min(max(k, 1), len(eps) - 1)
        val += eps[:k]
        train += eps[k:]
    return sorted(train), sorted(val)


def load_frames(ds, episodes: list[int], image_size: int, camera: str | None, progress=None) -> dict:
    """Images (N, 3, S, S) uint8 torch tensor, tactile (N, 12), action (N, 7), progress (N,), and
    ``next`` (N,): the row of the frame after each in its episode (its own row at the episode's end)."""
    import torch

    from tacodata.models.idvm import next_index, prepare_images

    images, sl = [], []
    iterator = episodes if progress is None else progress(episodes)
    for e in iterator:
        x = prepare_images(ds.frames(e, camera), image_size)
        images.append(x.mul_(255.0).round_().to(torch.uint8))
        sl.append(np.arange(ds.episode_slice(e).start, ds.episode_slice(e).stop))
    idx = np.concatenate(sl) if sl else np.zeros(0, dtype=np.int64)
    return {"images": torch.cat(images) if images else torch.zeros(0, 3, image_size, image_size, dtype=torch.uint8),
            "tactile": ds.column("observation.tactile")[idx].astype(np.float32),
            "action": ds.column("action")[idx].astype(np.float32),
            "progress": ds.column("progress")[idx].astype(np.float32),
            "next": next_index([len(x) for x in sl])}


def check_dataset(ds) -> None:
    """The columns training needs, with a hint for the missing one."""
    for name, hint in (("progress", " (run `tacodata annotate` first)"), ("action", ""),
                       ("observation.tactile", "")):
        if name not in ds.features:
            raise TacoError(f"{ds.root}: no column {name!r}{hint}")
    if ds.features["action"]["shape"] != [7]:
        raise TacoError(f"{ds.root}: action must have 7 values per frame, has shape {ds.features['action']['shape']}")
    if ds.features["observation.tactile"]["shape"] != [12]:
        raise TacoError(f"{ds.root}: observation.tactile must have 12 values per frame")
    if not ds.camera_keys:
        raise TacoError(f"{ds.root}: no camera (the IDVM needs frames)")


def _shift(x, pad: int, gen):
    """Random translation by up to ``pad`` px (replicate padding), one offset per sample."""
    import torch
    from torch.nn import functional as F

    if pad <= 0:
        return x
    b, _, h, w = x.shape
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (b,), generator=gen)
    oy = torch.randint(0, 2 * pad + 1, (b,), generator=gen)
    return torch.stack([xp[i, :, oy[i]:oy[i] + h, ox[i]:ox[i] + w] for i in range(b)])


def one_cycle(optim, lr: float, total: int):
    """OneCycle with at least one warm-up step; a constant rate below 3 steps, where OneCycle's two
    phases cannot both be non-empty (torch divides by their lengths)."""
    import torch

    if total < 3:
        return torch.optim.lr_scheduler.LambdaLR(optim, lambda step: 1.0)
    return torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=lr, total_steps=total, pct_start=max(0.1, 2 / total))


def train(ds, out: Path, opts: TrainOptions, *, on_step: Callable[[int, int, dict], None] | None = None,
          load_progress=None) -> tuple[Path, dict]:
    """Train, save the checkpoint directory ``out`` (must not exist), return (path, training record)."""
    import torch

    from tacodata.models.idvm import (
        IDVM,
        IMAGENET_MEAN,
        IMAGENET_STD,
        IDVMConfig,
        check_dinov2,
        loss_fn,
        save_checkpoint,
    )

    out = Path(out)
    if out.exists():
        raise TacoError(f"{out}: already exists (choose a new checkpoint path)")
    check_dataset(ds)
    if opts.camera is not None and opts.camera not in ds.camera_keys:
        raise TacoError(f"{ds.root}: no camera {opts.camera!r} (cameras: {', '.join(ds.camera_keys)})")
    if opts.batch_size < 1:
        raise BadParameter("batch_size", f"must be at least 1, got {opts.batch_size}")
    if opts.steps is None and (opts.epochs is None or opts.epochs < 1):
        raise BadParameter("epochs", f"must be at least 1, got {opts.epochs}")
    if opts.steps is not None and opts.steps < 1:
        raise BadParameter("steps", f"must be at least 1, got {opts.steps}")
    camera = opts.camera or ds.camera_keys[0]
    side = ds.episodes_sidecar.to_pylist()
    if any(r["source"] == "imagined" for r in side):
        raise TacoError(f"{ds.root}: has imagined episodes; train the IDVM on real demos and rollouts")
    outcomes = [r["outcome"] for r in side]
    if ds.num_episodes < 2 and opts.val_fraction > 0:
        raise TacoError(f"{ds.root}: {ds.num_episodes} episode; a validation split needs at least 2 "
                        "(or pass --val-fraction 0)")
    train_eps, val_eps = split_episodes(outcomes, opts.val_fraction, opts.seed)
    cfg = IDVMConfig(backbone=opts.backbone, frames=opts.frames, image_size=opts.image_size,
                     use_tactile=opts.use_tactile, camera=camera, tune_blocks=opts.tune_blocks)
    cfg.check("idvm train")
    if opts.backbone.startswith("dinov2:"):
        check_dinov2(opts.backbone.partition(":")[2])  # before minutes of frame decoding

    if opts.threads is not None:
        if opts.threads < 1:
            raise BadParameter("threads", f"must be at least 1, got {opts.threads}")
        torch.set_num_threads(opts.threads)
    torch.manual_seed(opts.seed)
    gen = torch.Generator().manual_seed(opts.seed)
    device = torch.device(opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    tr = load_frames(ds, train_eps, opts.image_size, camera, load_progress)
    va = load_frames(ds, val_eps, opts.image_size, camera) if val_eps else None

    # normalization from the training frames
    if opts.backbone == "cnn":
        imgs = tr["images"].float().div_(255.0)
        cfg.image_mean = imgs.mean((0, 2, 3)).tolist()
        cfg.image_std = imgs.std((0, 2, 3)).clamp_min(1e-3).tolist()
        del imgs
    else:
        cfg.image_mean, cfg.image_std = list(IMAGENET_MEAN), list(IMAGENET_STD)
    cfg.tactile_mean = tr["tactile"].mean(0).astype(float).tolist()
    cfg.tactile_std = np.maximum(tr["tactile"].std(0), 1e-3).astype(float).tolist()
    a_std = tr["action"].std(0)
    cfg.action_mean = tr["action"].mean(0).astype(float).tolist()
    cfg.action_std = np.where(a_std > 1e-8, a_std, 1.0).astype(float).tolist()
    model = IDVM(cfg).to(device)

    n = len(tr["progress"])
    per_epoch = max(1, math.ceil(n / opts.batch_size))
    total = opts.steps if opts.steps is not None else opts.epochs * per_epoch
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    sched = one_cycle(optim, opts.lr, total)
    t_tr = {k: torch.as_tensor(v) for k, v in tr.items()}

    def batch(data: dict, idx, aug: bool):
        img = data["images"][idx]
        if cfg.frames > 1:
            img = torch.cat([img, data["images"][data["next"][idx]]], dim=1)
        img = img.float().div_(255.0)
        if aug:
            img = _shift(img, opts.augment, gen)  # one offset for both frames of a pair: no false motion
        tac = data["tactile"][idx]
        if cfg.frames > 1:
            tac = torch.cat([tac, data["tactile"][data["next"][idx]]], dim=1)
        return (img.to(device), tac.to(device), data["action"][idx].to(device), data["progress"][idx].to(device))

    def validate() -> dict:
        if va is None:
            return {}
        model.eval()
        t_va = {k: torch.as_tensor(v) for k, v in va.items()}
        sums = {"loss": 0.0, "action": 0.0, "progress": 0.0}
        m = len(va["progress"])
        with torch.no_grad():
            for s in range(0, m, 256):
                idx = torch.arange(s, min(m, s + 256))
                loss, parts = loss_fn(model, *batch(t_va, idx, False))
                w = len(idx) / m
                sums["loss"] += float(loss) * w
                sums["action"] += parts["action"] * w
                sums["progress"] += parts["progress"] * w
        model.train()
        return sums

    history, best, best_state, best_step = [], math.inf, None, 0
    t0 = time.perf_counter()
    model.train()
    step, running = 0, None
    while step < total:
        perm = torch.randperm(n, generator=gen)
        for s in range(0, n, opts.batch_size):
            if step >= total:
                break
            loss, parts = loss_fn(model, *batch(t_tr, perm[s:s + opts.batch_size], True))
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            sched.step()
            step += 1
            lv = float(loss.detach())
            running = lv if running is None else 0.9 * running + 0.1 * lv
            end_of_epoch = step % per_epoch == 0 or step == total
            info = {"loss": running}
            if end_of_epoch:
                v = validate()
                history.append({"step": step, "train_loss": running, **{f"val_{k}": x for k, x in v.items()}})
                score = v.get("loss", running)
                if score < best:
                    best, best_step = score, step
                    best_state = {k: t.detach().clone() for k, t in model.state_dict().items()}
                info.update({f"val_{k}": x for k, x in v.items()})
            if on_step is not None:
                on_step(step, total, info)
    model.load_state_dict(best_state)
    record = {
        "dataset": str(ds.root), "dataset_id": (ds.lineage or {}).get("id"), "camera": camera,
        "train_episodes": train_eps, "val_episodes": val_eps, "train_frames": n,
        "val_frames": 0 if va is None else len(va["progress"]),
        "steps": total, "epochs": round(total / per_epoch, 2), "batch_size": opts.batch_size, "lr": opts.lr,
        "weight_decay": opts.weight_decay, "augment": opts.augment, "seed": opts.seed,
        "val_fraction": opts.val_fraction, "frames": cfg.frames, "best_step": best_step, "best_loss": best,
        "history": history, "seconds": round(time.perf_counter() - t0, 1), "device": str(device),
        "torch": torch.__version__,
    }
    save_checkpoint(model.cpu(), out, record)
    return out, record

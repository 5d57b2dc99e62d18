"""Training the wan generator (LoRA + tactile heads) on windows of T frames of a dataset's demos.

Runs through ``accelerate`` (``accelerate launch -m tacodata.cli wan train ...`` spreads it over
GPUs; a plain run uses one device), in bf16 on CUDA cards that support it, with gradient
checkpointing through the transformer blocks. Training resumes: every ``save_every`` steps the
trained tensors and the AdamW moments go to ``.<out>.resume/`` (safetensors + JSON, nothing
pickled), and a rerun of the same command continues from the last of them. Batches and noise of
step s are drawn from generators seeded by (seed, s), so a resumed run gives the same weights as
an uninterrupted one.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from tacodata.errors import TacoError
from tacodata.models import generator_data as gd
from tacodata.models.generator_data import windows
from tacodata.models.wan import WanConfig, WanGeneratorModel, build, config_doc, save_checkpoint

STATE = "state.safetensors"
STATE_DOC = "state.json"


@dataclass
class TrainOptions:
    steps: int = 2000
    batch_size: int = 1
    grad_accum: int = 1  # micro-batches per optimizer step
    lr: float = 1e-4
    weight_decay: float = 0.0
    warmup: int = 50
    seed: int = 0
    val_fraction: float = 0.1  # share of demonstration episodes held out (0: none)
    stride: int = 1
    save_every: int = 100  # steps between resumable states (0: never)
    gradient_checkpointing: bool = True
    mixed_precision: str | None = None  # "bf16", "fp16", "no"; None: bf16 on a CUDA card that has it
    device: str | None = None
    threads: int | None = None


def _lr(step: int, total: int, peak: float, warm: int) -> float:
    warm = max(1, min(warm, total // 10 or 1))
    if step < warm:
        return peak * (step + 1) / warm
    return peak * 0.5 * (1 + np.cos(np.pi * (step - warm) / max(1, total - warm)))


def resume_dir(out: Path) -> Path:
    return out.with_name(f".{out.name}.resume")


def _save_state(where: Path, model: WanGeneratorModel, opt, step: int, meta: dict, history: list) -> None:
    """Trained tensors + AdamW moments as safetensors, the rest as JSON; replaced atomically."""
    from safetensors.torch import save_file

    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in model.net.trained_state().items()}
    names = [n for n, p in model.net.named_parameters() if p.requires_grad]
    params = [p for p in model.net.parameters() if p.requires_grad]
    for name, p in zip(names, params, strict=True):
        for k, v in opt.state.get(p, {}).items():
            tensors[f"opt/{name}/{k}"] = torch.as_tensor(v).detach().cpu().contiguous()
    tmp = where.with_name(where.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(tensors, str(tmp / STATE))
    (tmp / STATE_DOC).write_text(json.dumps({**meta, "step": step, "history": history}, indent=1))
    old = where.with_name(where.name + ".old")
    if where.exists():
        where.rename(old)
    tmp.rename(where)
    shutil.rmtree(old, ignore_errors=True)


def _load_state(where: Path, model: WanGeneratorModel, opt, meta: dict) -> tuple[int, list]:
    from safetensors.torch import load_file

    doc = json.loads((where / STATE_DOC).read_text())
    mismatch = sorted(k for k in meta if doc.get(k) != meta[k])
    if mismatch:
        raise TacoError(f"{where}: an interrupted run with other settings ({', '.join(mismatch)}) is in the way; "
                        "rerun it with the same options, or remove the directory to start over")
    tensors = load_file(str(where / STATE))
    model.net.load_trained_state({k[6:]: v for k, v in tensors.items() if k.startswith("model/")})
    for name, p in model.net.named_parameters():
        if not p.requires_grad:
            continue
        st = {k.rsplit("/", 1)[1]: v.to(p.device) for k, v in tensors.items()
              if k.startswith(f"opt/{name}/") and k.count("/") == name.count("/") + 2}
        if st:
            st["step"] = st["step"].cpu()
            opt.state[p] = st
    return int(doc["step"]), list(doc["history"])


def train(ds, out: Path, cfg: WanConfig, opts: TrainOptions,
          on_step: Callable[[int, int, dict], None] | None = None) -> tuple[Path, dict, WanGeneratorModel]:
    """Train on ``ds``'s demonstrations, write ``out``: (path, training record, model)."""
    with gd.torch_threads(opts.threads):
        return _train(ds, Path(out), cfg, opts, on_step)


def _train(ds, out: Path, cfg: WanConfig, opts: TrainOptions, on_step):
    try:
        from accelerate import Accelerator
    except ImportError:
        raise TacoError("wan train: needs accelerate (install the extra: pip install 'tacodata[wan]')") from None

    gd.check_run("wan", out, opts.val_fraction)
    if opts.steps < 1 or opts.batch_size < 1 or opts.grad_accum < 1 or opts.stride < 1 or opts.save_every < 0:
        raise TacoError("wan train: steps, batch size, grad-accum and stride must be positive, save-every >= 0")
    if opts.mixed_precision not in (None, "no", "bf16", "fp16"):
        raise TacoError(f"wan train: mixed precision is 'no', 'bf16' or 'fp16', got {opts.mixed_precision!r}")
    camera = gd.resolve_camera(ds, cfg)
    device = torch.device(opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    precision = opts.mixed_precision or ("bf16" if device.type == "cuda" and torch.cuda.is_bf16_supported()
                                         else "no")
    accel = Accelerator(mixed_precision=precision, cpu=device.type == "cpu",
                        gradient_accumulation_steps=opts.grad_accum)
    device = accel.device
    length = cfg.horizon + 1
    _, train_eps, val_eps = gd.split_demos(ds, opts.val_fraction, opts.seed)
    torch.manual_seed(opts.seed)  # LoRA and tactile-head initialization
    model = build(cfg, device, torch.bfloat16 if precision == "bf16" else torch.float32)

    t0 = time.perf_counter()
    train_data = gd.load_episodes(ds, train_eps, cfg.height, cfg.width, camera)
    val_data = gd.load_episodes(ds, val_eps, cfg.height, cfg.width, camera)
    train_wins = gd.train_windows(ds, train_data, length, opts.stride)
    t_mean, t_std = gd.tactile_norm(train_data)
    model.net.heads.tactile_mean.copy_(torch.as_tensor(t_mean))
    model.net.heads.tactile_std.copy_(torch.as_tensor(t_std))
    model.net.gradient_checkpointing = opts.gradient_checkpointing

    params = [p for p in model.net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    meta = {"format": "tacodata-wan-resume", "dataset_id": (ds.lineage or {}).get("id"), "config": config_doc(cfg),
            "options": {k: v for k, v in asdict(opts).items() if k not in ("threads", "device", "save_every")}}
    state_dir = resume_dir(out)
    net, opt_acc = accel.prepare(model.net, opt)  # net: DDP-wrapped when launched on several GPUs
    start, hist = 0, []
    if (state_dir / STATE_DOC).is_file():
        start, hist = _load_state(state_dir, model, opt, meta)

    model.net.train()
    tasks_all = sorted({e["task"] for e in train_data + val_data})
    model.text_embeddings(tasks_all)  # one UMT5 pass per task, cached
    model.offload_text_encoder()  # 11 GB of bf16 weights off the GPU for the rest of training
    for step in range(start, opts.steps):
        for g in opt_acc.param_groups:
            g["lr"] = _lr(step, opts.steps, opts.lr, opts.warmup)
        parts_acc = []
        for micro in range(opts.grad_accum):
            rank = accel.process_index  # each GPU of a data-parallel run draws its own windows
            pick = np.random.default_rng([opts.seed, step, micro, rank]).integers(len(train_wins),
                                                                                  size=opts.batch_size)
            wins = [train_wins[j] for j in pick]
            frames = np.stack([train_data[i]["frames"][s:s + length] for i, s in wins])
            tac = np.stack([train_data[i]["tactile"][s:s + length] for i, s in wins])
            fr = torch.as_tensor(frames, device=device).permute(0, 1, 4, 2, 3).float() / 255.0
            gen = torch.Generator(device=device).manual_seed(int(opts.seed * 1_000_003 + step * 101 + micro
                                                                 + rank * 7919))
            with accel.accumulate(net), accel.autocast():
                loss, parts = model.flow_loss(fr, torch.as_tensor(tac, device=device),
                                              [train_data[i]["task"] for i, _ in wins], gen, net=net)
                accel.backward(loss)
                if accel.sync_gradients:
                    accel.clip_grad_norm_(params, 1.0)
                opt_acc.step()
                opt_acc.zero_grad(set_to_none=True)
            parts_acc.append(parts)
        parts = {k: float(np.mean([p[k] for p in parts_acc])) for k in parts_acc[0]}
        hist.append(parts)
        if opts.save_every and (step + 1) % opts.save_every == 0 and step + 1 < opts.steps and accel.is_main_process:
            _save_state(state_dir, model, opt, step + 1, meta, hist)
        if on_step:
            on_step(step + 1, opts.steps, parts)
    model.net.eval()
    seconds = time.perf_counter() - t0
    val_wins = windows(val_data, length, max(1, cfg.horizon))
    evaluation = (tactile_nrmse(model, val_data, val_wins[:16], length, t_std, opts.seed)
                  if val_wins and accel.is_main_process else None)

    def smooth(xs):
        k = max(1, len(xs) // 10)
        return float(np.mean(xs[:k])), float(np.mean(xs[-k:]))

    record = {"dataset": str(ds.root), "dataset_id": (ds.lineage or {}).get("id"), "camera": camera,
              "train_episodes": train_eps, "val_episodes": val_eps, "train_windows": len(train_wins),
              "options": asdict(opts), "device": str(device), "mixed_precision": precision, "seconds": seconds,
              "resumed_from_step": start, "loss_first_last": list(smooth([h["loss"] for h in hist])),
              "history": hist[:: max(1, len(hist) // 200)], "tactile_mean": t_mean.tolist(),
              "tactile_std": t_std.tolist(), "heldout": evaluation}
    if accel.is_main_process:
        save_checkpoint(model, out, record)
        shutil.rmtree(state_dir, ignore_errors=True)
    accel.wait_for_everyone()
    return out, record, model


def tactile_nrmse(model: WanGeneratorModel, episodes: list[dict], wins: list[tuple[int, int]], length: int,
                  std: np.ndarray, seed: int = 0) -> dict:
    """Per-channel RMSE of sampled tactile (frames 1..T−1) over training-set stds, and the same for
    holding F_0 constant (the baseline a generator has to beat)."""
    errs, hold = [], []
    for k, (i, s) in enumerate(wins):
        e = episodes[i]
        img = torch.as_tensor(e["frames"][s]).permute(2, 0, 1).float() / 255.0
        real = e["tactile"][s:s + length]
        _, pred = model.sample(img, torch.as_tensor(real[0]), e["task"], [seed + k], length)
        errs.append((pred[0, 1:].cpu().numpy() - real[1:]) ** 2)
        hold.append((real[:1] - real[1:]) ** 2)
    per_channel = lambda x: np.sqrt(np.concatenate(x).mean(axis=0)) / std  # noqa: E731
    return {"nrmse": float(per_channel(errs).mean()), "nrmse_hold_f0": float(per_channel(hold).mean()),
            "windows": len(wins)}

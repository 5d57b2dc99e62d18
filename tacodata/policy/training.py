"""``train_policy``: train the ``taco`` policy on a tacodata output, CPU-fast, same model as lerobot-train.

The model, the processors (lerobot's ``make_pre_post_processors``) and the loss are the ones
``lerobot-train --policy.type=taco`` uses; only the data path differs: the episodes are decoded
once into memory at the policy's image size, and the tactile windows and action chunks are cut
with lerobot's padding rule (indices clamped to the episode, ``action_is_pad`` past its end),
so a few thousand steps run in minutes on a CPU instead of decoding video every step.

The output directory is what ``TacoPolicy.from_pretrained`` and ``make_pre_post_processors(...,
pretrained_path=...)`` load: ``config.json``, ``model.safetensors``, the two processor files,
plus ``training.json``. It is staged in a hidden sibling directory and renamed into place.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.errors import TacoError

REQUIRED = ("observation.state", "action")
# Normalisation floor for the mean/std statistics (units of the feature: m, rad, N, N·m). A channel
# that is constant in the warm-start data (the expert's rotation actions are exactly 0) has std 0;
# lerobot divides by std + 1e-8, so the 0.002 rad wrist noise of a scripted episode or an IDVM
# label became a 2e5 target and post-training diverged (the "collapse to no grasp", RESULTS-policy).
# 1e-3 was not enough (BC from π₀ on demos + scripted episodes: 0/30 at 1e-3, 22/30 at 1e-2): the
# 0.002-0.01 rad wrist noise still made targets of up to 10 standard deviations.
STD_FLOOR = 1e-2


POST_TACTILE_DROPOUT = 0.0   # tactile dropout and noise of a warm-started (post-training) run
POST_TACTILE_NOISE = 0.0
# The learning rate of a warm-started run unless ``lr`` is given: a tenth of the warm start's 1e-3.
# At 1e-3, 800 steps of CFG-RL from π₀ on rollouts plus corrections forgot the grasp (no grasp 64
# of 100 held-out episodes against π₀'s 20); at 1e-4 it kept it (2 of 100) and scored 0.60
# against π₀'s 0.50 (RESULTS-policy.md, session 6).
POST_LR = 1e-4


def floor_stats(stats: dict) -> dict:
    """``stats`` with every ``std`` raised to at least :data:`STD_FLOOR` (images untouched)."""
    out = {}
    for key, sub in stats.items():
        sub = dict(sub)
        if "std" in sub and not key.startswith("observation.image"):
            std = np.asarray(sub["std"].cpu() if hasattr(sub["std"], "cpu") else sub["std"], dtype=np.float64)
            sub["std"] = np.maximum(std, STD_FLOOR).astype(np.float32)
        out[key] = sub
    return out


def _processor_stats(pre) -> dict:
    """The normalisation statistics a loaded preprocessor holds."""
    for step in getattr(pre, "steps", []):
        if getattr(step, "stats", None):
            return {k: {n: np.asarray(v.cpu() if hasattr(v, "cpu") else v) for n, v in sub.items()}
                    for k, sub in step.stats.items()}
    raise TacoError("policy train: the warm-start policy's preprocessor holds no normalisation statistics")


def _check_inputs(dataset, out: Path, *, steps: int, guidance: float, use_advantage: bool, use_tactile: bool,
                  init, lr: float | None = None) -> None:
    if steps < 1:
        raise TacoError(f"policy train: --steps must be >= 1, got {steps}")
    if lr is not None and not (np.isfinite(lr) and lr > 0):
        raise TacoError(f"policy train: --lr must be a positive number, got {lr}")
    if not np.isfinite(guidance) or guidance < 1.0:
        raise TacoError(f"policy train: --guidance must be >= 1 (w in u_null + w (u_1 - u_null)), got {guidance}")
    if out.exists():
        raise TacoError(f"{out}: already exists; choose a new output directory")
    if not out.parent.exists():
        raise TacoError(f"{out.parent}: parent directory does not exist")
    for k in REQUIRED:
        if k not in dataset.features:
            raise TacoError(f"{dataset.root}: no {k!r} column; the policy needs it")
    if not dataset.camera_keys:
        raise TacoError(f"{dataset.root}: no camera; the policy needs images")
    if use_tactile and "observation.tactile" not in dataset.features:
        raise TacoError(f"{dataset.root}: no 'observation.tactile' column (use --no-tactile to train without)")
    if use_advantage and "advantage" not in dataset.features:
        raise TacoError(f"{dataset.root}: no 'advantage' column; label it first (tacodata label) or "
                        "use --no-advantage for plain behaviour cloning")
    if dataset.num_frames == 0:
        raise TacoError(f"{dataset.root}: the dataset has no frames")
    if init is not None:
        cfg_file = Path(init) / "config.json"
        if not cfg_file.is_file() or not (Path(init) / "model.safetensors").is_file():
            raise TacoError(f"{init}: not a trained policy directory (config.json and model.safetensors needed)")
        kind = json.loads(cfg_file.read_text()).get("type")
        if kind != "taco":
            raise TacoError(f"{init}: a {kind!r} policy; --init needs a 'taco' policy")


class FrameBank:
    """Every frame of the dataset in memory, and lerobot-style windows cut from it."""

    def __init__(self, ds, image_size: int, chunk: int, history: int, use_advantage: bool):
        import torch

        from tacodata.models.idvm import prepare_images

        self.cameras = list(ds.camera_keys)
        imgs = {k: [] for k in self.cameras}
        for e in range(ds.num_episodes):
            for k in self.cameras:
                x = prepare_images(ds.frames(e, k), image_size)
                imgs[k].append(x.mul_(255.0).round_().to(torch.uint8))
        self.images = {k: torch.cat(v) for k, v in imgs.items()}
        self.state = torch.as_tensor(ds.column("observation.state").astype(np.float32))
        self.tactile = (torch.as_tensor(ds.column("observation.tactile").astype(np.float32))
                        if "observation.tactile" in ds.features else None)
        self.action = torch.as_tensor(ds.column("action").astype(np.float32))
        self.label = (torch.as_tensor(ds.column("advantage").astype(np.int64).reshape(-1))
                      if use_advantage else None)
        from tacodata.policy.modeling_taco import episode_clock

        n = ds.num_frames
        first, denom = episode_clock(ds)          # a correction continues its parent's clock
        start, stop = np.zeros(n, np.int64), np.zeros(n, np.int64)
        ep_first, ep_denom = np.zeros(n, np.int64), np.ones(n, np.int64)
        for e in range(ds.num_episodes):
            sl = ds.episode_slice(e)
            start[sl], stop[sl] = sl.start, sl.stop
            ep_first[sl], ep_denom[sl] = first[e], denom[e]
        self.start, self.stop = torch.as_tensor(start), torch.as_tensor(stop)
        pos = torch.arange(n) - self.start + torch.as_tensor(ep_first)
        self.fraction = pos.float() / torch.as_tensor(ep_denom).float()
        self.n, self.chunk, self.history = n, chunk, history

    def batch(self, idx):
        import torch

        start, stop = self.start[idx, None], self.stop[idx, None]
        a_idx = idx[:, None] + torch.arange(self.chunk)[None]
        pad = a_idx >= stop
        a_idx = torch.minimum(a_idx, stop - 1)
        out = {k: v[idx].float().div_(255.0) for k, v in self.images.items()}
        out["observation.state"] = self.state[idx]
        out["action"] = self.action[a_idx]
        out["action_is_pad"] = pad
        if self.tactile is not None:
            t_idx = torch.maximum(idx[:, None] + torch.arange(1 - self.history, 1)[None], start)
            out["observation.tactile"] = self.tactile[t_idx]
        extra = {"frame_fraction": self.fraction[idx]}
        if self.label is not None:
            extra["advantage"] = self.label[idx]
        return out, extra


def _metadata(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("local/taco", root=root)


def check_policy_options(options: dict | None, values_with: dict | None = None) -> None:
    """``options`` name ``TacoConfig`` fields (not the features, which the dataset sets), else a
    TacoError. With ``values_with`` (the run's other ``TacoConfig`` fields, e.g. ``chunk_size``)
    the values are checked too, by ``TacoConfig``'s own checks: what a recipe's policy section does
    at load, before any work."""
    from tacodata.policy.configuration_taco import TacoConfig

    for name in options or {}:
        if name not in TacoConfig.__dataclass_fields__ or name in ("input_features", "output_features"):
            raise TacoError(f"unknown policy option {name!r} (a TacoConfig field)")
    if values_with is not None:
        try:
            TacoConfig(device="cpu", push_to_hub=False, **{**values_with, **(options or {})})
        except (TypeError, ValueError) as exc:
            raise TacoError(str(exc)) from None


def train_policy(dataset, out, *, steps: int = 2000, guidance: float = 1.5, use_advantage: bool = True,
                 use_tactile: bool = True, init=None, seed: int = 0, batch_size: int = 64,
                 chunk_size: int | None = None, n_action_steps: int | None = None, flow_steps: int | None = None,
                 lr: float | None = None, threads: int | None = None, options: dict | None = None,
                 progress=None) -> Path:
    """Train the ``taco`` policy on ``dataset`` (a path or an opened tacodata Dataset) into the
    new directory ``out``; returns ``out``.

    ``init``: a trained ``taco`` policy directory to warm-start from; its weights, architecture
    and normalisation statistics are kept and its image trunk is frozen (knowledge insulation),
    so only the tactile encoder, the adaptation layers and the action expert are updated.
    A warm start trains at :data:`POST_LR` unless ``lr`` is given.
    ``options``: other ``TacoConfig`` fields to set (e.g. ``tactile_dropout``), warm start included.
    ``progress``: an optional callback ``progress(step, steps, loss)``.
    """
    ds = dataset if isinstance(dataset, td.Dataset) else _open(dataset)
    out = Path(out)
    _check_inputs(ds, out, steps=steps, guidance=guidance, use_advantage=use_advantage,
                  use_tactile=use_tactile, init=init, lr=lr)

    import torch
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from safetensors.torch import load_model

    from tacodata.policy.configuration_taco import TacoConfig, load_config
    from tacodata.policy.modeling_taco import TacoPolicy
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    lengths = ds.lengths

    if init is not None:
        cfg = load_config(init)
        cfg.device = "cpu"
        cfg.pretrained_path = None
        # Post-training sees the tactile channel whole (unless ``options`` say otherwise): the
        # dropout and noise keep π₀ from reading six demos' force trace as a clock, but the
        # correction a post-trained policy must learn is a response to force (measured:
        # RESULTS-policy.md, "Post-training with the tactile channel whole").
        cfg.tactile_dropout, cfg.tactile_noise = POST_TACTILE_DROPOUT, POST_TACTILE_NOISE
        cfg.optimizer_lr, cfg.optimizer_decay_lr = POST_LR, None
    else:
        cfg = TacoConfig(device="cpu", push_to_hub=False)
        features = dataset_to_policy_features(_metadata(ds.root).features)
        cfg.output_features = {k: f for k, f in features.items() if k == "action"}
        cfg.input_features = {k: f for k, f in features.items() if k != "action"}
        cfg.episode_length = int(np.median(lengths)) if len(lengths) else cfg.episode_length
    cfg.guidance = float(guidance)
    cfg.use_advantage = bool(use_advantage)
    cfg.use_tactile = bool(use_tactile)
    for name, value in (("chunk_size", chunk_size), ("n_action_steps", n_action_steps),
                        ("flow_steps", flow_steps), ("optimizer_lr", lr)):
        if value is not None:
            if init is not None and name == "chunk_size" and value != cfg.chunk_size:
                raise TacoError(f"{init}: chunk_size {cfg.chunk_size} is fixed by the warm start")
            setattr(cfg, name, value)
    try:
        check_policy_options(options)
    except TacoError as exc:
        raise TacoError(f"policy train: {exc}") from None
    for name, value in (options or {}).items():
        setattr(cfg, name, value)
    if cfg.optimizer_decay_lr is not None:
        cfg.scheduler_decay_steps = steps       # the decay spans this run
    try:
        cfg.__post_init__()
    except ValueError as exc:
        raise TacoError(f"policy train: {exc}") from None
    _check_features(cfg, ds)

    policy = TacoPolicy(cfg)
    if init is not None:
        load_model(policy, str(Path(init) / "model.safetensors"), strict=True)
        policy.freeze_trunk()
        pre, _ = make_pre_post_processors(cfg, pretrained_path=str(init))
        stats = _processor_stats(pre)       # the warm start's statistics, kept (its weights expect them)
    else:
        stats = _metadata(ds.root).stats
    pre, post = make_pre_post_processors(cfg, dataset_stats=floor_stats(stats))
    policy.train()

    bank = FrameBank(ds, cfg.image_size, cfg.chunk_size, cfg.tactile_history, cfg.use_advantage)
    optim_cfg = cfg.get_optimizer_preset()
    optimizer = optim_cfg.build(policy.get_optim_params())
    live = [p for p in policy.parameters() if p.requires_grad]
    sched_cfg = cfg.get_scheduler_preset()
    scheduler = sched_cfg.build(optimizer, steps) if sched_cfg is not None else None
    losses = []
    for step in range(steps):
        idx = torch.randint(0, bank.n, (batch_size,), generator=rng)
        obs, extra = bank.batch(idx)
        batch = pre(obs)
        batch.update(extra)
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(live, optim_cfg.grad_clip_norm)
        optimizer.step()
        policy.update()
        if scheduler is not None:
            scheduler.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(step + 1, steps, losses[-1])
    seconds = time.perf_counter() - t0
    averaged = policy.has_average
    policy.adopt_average()
    seen = torch.unique(bank.label).tolist() if bank.label is not None else []
    settled = policy.settle_unseen_labels(seen)

    stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    try:
        policy.eval()
        policy.save_pretrained(stage)
        pre.save_pretrained(stage)
        post.save_pretrained(stage)
        tail = losses[-max(1, min(50, len(losses))):]
        doc = {"dataset": str(Path(ds.root).resolve()), "steps": steps, "batch_size": batch_size, "seed": seed,
               "guidance": cfg.guidance, "use_advantage": cfg.use_advantage, "use_tactile": cfg.use_tactile,
               "init": str(Path(init).resolve()) if init is not None else None,
               "frozen": ["model.trunk"] if cfg.freeze_trunk else [],
               "labels_trained": policy.config.labels_trained, "labels_set_to_null": settled,
               "parameters": sum(p.numel() for p in policy.parameters()),
               "trainable_parameters": sum(p.numel() for p in live),
               "frames": int(ds.num_frames), "episodes": int(ds.num_episodes),
               "lr": cfg.optimizer_lr, "decay_lr": cfg.optimizer_decay_lr,
               "weights": "average" if averaged else "last",
               "final_lr": float(optimizer.param_groups[0]["lr"]),
               "seconds": round(seconds, 2), "final_loss": float(np.mean(tail)),
               "loss_every_100": [round(float(np.mean(losses[i:i + 100])), 5) for i in range(0, len(losses), 100)]}
        (stage / "training.json").write_text(json.dumps(doc, indent=2) + "\n")
        stage.rename(out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return out


def _open(path):
    p = Path(path)
    if not td.is_dataset(p):
        raise TacoError(f"{p}: not a LeRobot v3.0 dataset")
    return td.open(p)


def _check_features(cfg, ds) -> None:
    """A warm start must see the same inputs and action size it was trained on."""
    try:
        cfg.validate_features()
    except ValueError as exc:
        raise TacoError(f"{ds.root}: {exc}") from None
    for key, ft in {**cfg.input_features, **cfg.output_features}.items():
        if key not in ds.features:
            raise TacoError(f"{ds.root}: the policy reads {key!r}, which the dataset lacks")
        shape = tuple(ds.features[key]["shape"])
        if ds.features[key].get("dtype") in ("video", "image"):
            continue
        if tuple(ft.shape) != shape:
            raise TacoError(f"{ds.root}: {key!r} has shape {shape}, the policy expects {tuple(ft.shape)}")

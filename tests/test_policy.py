"""The ``taco`` CFG-RL policy: the label decides the guided action, lerobot's own data path and
``lerobot-train`` carry the label, knowledge insulation freezes exactly the image trunk, and the
CLI refuses bad inputs. Real lerobot, real MuJoCo datasets; nothing is mocked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import cli as run_cli
from tests.conftest import tree_digest

pytest.importorskip("lerobot")
torch = pytest.importorskip("torch")

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "OMP_NUM_THREADS": "1",
       "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def cli(*args, timeout=300):
    return run_cli(*args, env=ENV, timeout=timeout)


def write_label_dataset(root: Path, *, episodes: int = 8, length: int = 20, size: int = 32, seed: int = 0):
    """Observations drawn independently of y; the action's x is +0.4 where y = 1 and -0.4 where
    y = 0, so only the label can tell the policy which way to move."""
    import tacodata.dataset as td
    from tacodata import synthetic

    rng = np.random.default_rng(seed)
    feats = {**synthetic.features(size), "advantage": {"dtype": "int64", "shape": [1], "names": None}}
    eps = []
    for i, (cols, task, side) in enumerate(synthetic.episodes(episodes // 2, episodes - episodes // 2,
                                                              length=length, size=size, seed=seed)):
        y = i % 2
        act = rng.normal(0, 0.02, (length, 7)).astype(np.float32)
        act[:, 0] += 0.4 if y else -0.4
        cols = {**cols, "action": act, "advantage": np.full((length, 1), y, dtype=np.int64)}
        eps.append(td.Episode(cols, task, {**side, "source": "demo", "outcome": "success",
                                           "failure_onset": -1}))
    return td.append_episodes(None, eps, root, stage="synthetic", fps=10, features=feats, robot_type="fr3",
                              sidecars={"robot.json": synthetic.ROBOT_JSON})


@pytest.fixture(scope="module")
def label_ds(tmp_path_factory):
    return write_label_dataset(tmp_path_factory.mktemp("policy") / "ydecides")


@pytest.fixture(scope="module")
def sim_train(tmp_path_factory):
    """A small labelled simulator dataset: tacodata sim + label (y = 0 from each failure onset)."""
    from tacodata.sim import generate
    from tacodata.stages.label import label

    base = tmp_path_factory.mktemp("policy_sim")
    ds = generate("wipe_whiteboard", base / "sim", demos=2, rollouts=2, seed=3, size=32, length=20, workers=1,
                  progress=False)
    return label(ds, out=base / "train", onsets="annotated")


def _load(path):
    from lerobot.policies.factory import make_pre_post_processors

    from tacodata.policy.modeling_taco import TacoPolicy

    policy = TacoPolicy.from_pretrained(path)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


def test_label_decides_guided_action(label_ds, tmp_path):
    from tacodata.policy import train_policy
    from tacodata.policy.training import FrameBank

    out = train_policy(label_ds, tmp_path / "pi", steps=300, batch_size=32, guidance=2.0, threads=1, seed=0)
    policy, pre, post = _load(out)
    assert policy.config.guidance == 2.0 and policy.config.use_advantage
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, extra = bank.batch(torch.arange(0, label_ds.num_frames, 3))
    batch = pre(obs)
    batch["frame_fraction"] = extra["frame_fraction"]
    noise = torch.randn(len(extra["frame_fraction"]), policy.config.chunk_size, 7,
                        generator=torch.Generator().manual_seed(0))

    def x_of(**kw):
        return post(policy.predict_action_chunk(batch, noise=noise, **kw))[..., 0].mean().item()

    pos, neg = x_of(label=1), x_of(label=0, guidance=1.0)
    cond, null = x_of(label=1, guidance=1.0), x_of(label=None)
    # the same observations and noise: only y moves the action, to the side its label had in the
    # data (+0.4 / -0.4); the null label sits between (measured here: 0.58, -0.31, -0.03)
    assert pos > 0.25 and neg < -0.15 and pos - neg > 0.5, (pos, neg)
    assert neg < null < pos, (neg, null, pos)
    assert pos >= cond - 0.02   # guidance w = 2 pushes at least as far towards y = 1 as conditioning alone


def test_lerobot_data_path_carries_the_label(label_ds):
    """lerobot's dataset (with the policy's delta windows), make_policy and the preprocessor from
    make_pre_post_processors, as lerobot-train uses them: the preprocessor drops ``advantage``,
    and the policy recovers each sample's label from ``index``."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from tacodata._quiet import video_backend
    from tacodata.policy import TacoConfig

    meta = LeRobotDatasetMetadata("local/y", root=label_ds.root)
    cfg = TacoConfig(device="cpu", push_to_hub=False)
    policy = make_policy(cfg, ds_meta=meta)
    assert set(cfg.input_features) == {"observation.images.front", "observation.state", "observation.tactile"}
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("local/y", root=label_ds.root, delta_timestamps=resolve_delta_timestamps(cfg, meta),
                        video_backend=video_backend())
    loader = torch.utils.data.DataLoader(ds, batch_size=12, shuffle=True, generator=torch.Generator().manual_seed(1))
    raw = next(iter(loader))
    assert raw["observation.tactile"].shape[1:] == (8, 12) and raw["action"].shape[1:] == (8, 7)
    batch = pre(raw)
    assert "advantage" not in batch        # lerobot 0.6.1's batch_to_transition drops it
    want = label_ds.column("advantage").reshape(-1)[raw["index"].numpy()]
    assert np.array_equal(policy._labels(batch).numpy(), want)
    assert np.array_equal(want, raw["advantage"].reshape(-1).numpy())
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


def test_lerobot_train_then_from_pretrained(sim_train, tmp_path):
    """``lerobot-train --policy.type=taco`` with plugin discovery, on a tacodata output; the
    checkpoint reloads with from_pretrained and drives the simulator's interface."""
    from tacodata.policy import load_sim_policy

    exe = Path(sys.executable).with_name("lerobot-train")
    res = subprocess.run([str(exe), "--policy.discover_packages_path=tacodata.policy", "--policy.type=taco",
                          f"--dataset.root={sim_train.root}", "--dataset.repo_id=local/train",
                          "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
                          "--steps=2", "--batch_size=2", "--save_freq=2", "--log_freq=1", "--num_workers=0",
                          f"--output_dir={tmp_path / 'run'}"], capture_output=True, text=True, env=ENV, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "flow_mse" in res.stderr + res.stdout
    ckpt = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "taco" and cfg["use_advantage"] is True
    policy, _, _ = _load(ckpt)
    assert set(policy.config.input_features) == {"observation.images.front", "observation.state",
                                                 "observation.tactile"}
    sim = load_sim_policy(ckpt)
    frames = sim_train.frames(0)
    cols = sim_train.episode_columns(0, ["observation.state", "observation.tactile"])
    sim.reset()
    acts = [sim.act({"observation.images.front": frames[t], "observation.state": cols["observation.state"][t],
                     "observation.tactile": cols["observation.tactile"][t], "task": "wipe", "frame_index": t,
                     "episode_length": 20}) for t in range(6)]
    assert all(a.shape == (7,) and a.dtype == np.float32 and np.isfinite(a).all() for a in acts)

    def first(adapter, before: int):
        """The first action of the adapter's second episode, after ``before`` actions in its first."""
        for t in range(before):
            adapter.act(obs(t))
        adapter.reset()
        adapter.reset()                       # a reset with no action in between starts no episode
        return adapter.act(obs(0))

    def obs(t):
        return {"observation.images.front": frames[t], "observation.state": cols["observation.state"][t],
                "observation.tactile": cols["observation.tactile"][t], "task": "wipe", "frame_index": t,
                "episode_length": 20}

    # each episode draws its own noise: the second episode's first action is not the first's ...
    second = first(load_sim_policy(ckpt), 6)
    assert not np.array_equal(second, acts[0])
    # ... it is reproducible for the seed, whatever the first episode did (queue and history cleared)
    assert np.array_equal(first(load_sim_policy(ckpt), 1), second)
    assert not np.array_equal(first(load_sim_policy(ckpt, seed=1), 6), second)
    fresh = load_sim_policy(ckpt)
    fresh.reset()
    assert np.array_equal(fresh.act(obs(0)), acts[0])   # the first episode's noise: the same for the seed


def test_knowledge_insulation_freezes_exactly_the_trunk(sim_train, tmp_path):
    from safetensors.torch import load_file

    from tacodata.policy import train_policy

    base = train_policy(sim_train, tmp_path / "pi0", steps=3, batch_size=8, threads=1, use_advantage=False)
    post = train_policy(sim_train, tmp_path / "pi1", steps=3, batch_size=8, threads=1, init=base, seed=1)
    rec = json.loads((post / "training.json").read_text())
    assert rec["frozen"] == ["model.trunk"] and rec["init"] == str(base.resolve())
    w0, w1 = load_file(base / "model.safetensors"), load_file(post / "model.safetensors")
    assert w0.keys() == w1.keys()
    trunk = {k for k in w0 if k.startswith("model.trunk.")}
    assert trunk and all(torch.equal(w0[k], w1[k]) for k in trunk)
    for part in ("model.tactile_encoder.", "model.expert.", "model.sigma_embed.", "model.label_embed."):
        keys = [k for k in w0 if k.startswith(part)]
        assert keys and any(not torch.equal(w0[k], w1[k]) for k in keys), part
    assert any(not torch.equal(w0[k], w1[k]) for k in w0 if ".ada." in k)   # the adaptation layers
    policy, _, _ = _load(post)
    frozen = {n for n, p in policy.named_parameters() if not p.requires_grad}
    assert policy.config.freeze_trunk and frozen == {n for n, _ in policy.named_parameters()
                                                     if n.startswith("model.trunk.")}
    assert len(policy.get_optim_params()) == sum(1 for n, _ in policy.named_parameters() if n not in frozen)
    # post-training runs at a tenth of the warm start's learning rate unless told otherwise
    from tacodata.policy.configuration_taco import TacoConfig
    from tacodata.policy.training import POST_LR
    base_policy, _, _ = _load(base)
    assert base_policy.config.optimizer_lr == TacoConfig().optimizer_lr > POST_LR == policy.config.optimizer_lr
    told = train_policy(sim_train, tmp_path / "pi1-lr", steps=1, batch_size=8, threads=1, init=base, lr=3e-4)
    assert _load(told)[0].config.optimizer_lr == 3e-4


def test_cosine_decay_reaches_its_floor_and_post_training_is_constant(sim_train, tmp_path):
    """The warm start decays the learning rate (lerobot's cosine schedule) from optimizer_lr to
    optimizer_decay_lr, POST_LR by default, over the run; a warm start from it trains at the
    constant POST_LR; optimizer_decay_lr None is a constant rate."""
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy
    from tacodata.policy.training import POST_LR

    base = train_policy(sim_train, tmp_path / "pi0", steps=6, batch_size=8, threads=1)
    rec = json.loads((base / "training.json").read_text())
    assert rec["lr"] == 1e-3 and rec["decay_lr"] == POST_LR and rec["final_lr"] == pytest.approx(POST_LR)
    cfg = _load(base)[0].config
    assert cfg.scheduler_decay_steps == 6 and cfg.get_scheduler_preset().decay_lr == POST_LR
    post = train_policy(sim_train, tmp_path / "pi1", steps=2, batch_size=8, threads=1, init=base)
    rec = json.loads((post / "training.json").read_text())
    assert rec["decay_lr"] is None and rec["final_lr"] == rec["lr"] == POST_LR
    flat = train_policy(sim_train, tmp_path / "flat", steps=3, batch_size=8, threads=1,
                        options={"optimizer_decay_lr": None})
    rec = json.loads((flat / "training.json").read_text())
    assert rec["final_lr"] == rec["lr"] == 1e-3 and _load(flat)[0].config.get_scheduler_preset() is None
    with pytest.raises(TacoError, match="optimizer_decay_lr"):
        train_policy(sim_train, tmp_path / "bad", steps=2, batch_size=8, threads=1,
                     options={"optimizer_decay_lr": 2e-3})
    assert not (tmp_path / "bad").exists()


def test_weight_average_is_what_is_saved(sim_train, tmp_path):
    """With ema_power the saved weights are the moving average (decay 1 - (1 + k)^-p), not the last
    iterate; training itself is unchanged; a checkpoint written mid-run holds the average and
    leaves the live weights as they were; a bad power is refused with nothing written."""
    from safetensors.torch import load_file

    from tacodata.errors import TacoError
    from tacodata.policy import train_policy

    policy = _load(train_policy(sim_train, tmp_path / "pi0", steps=2, batch_size=8, threads=1))[0]
    policy.config.ema_power = 1.0
    w = policy.model.expert.out.weight
    with torch.no_grad():
        w.fill_(1.0)
        policy.update()                      # k = 0: decay 0, the average is the weights
        w.fill_(3.0)
        policy.update()                      # k = 1: decay 1 - 2^-1 = 0.5
    assert policy.has_average
    policy.save_pretrained(tmp_path / "ckpt")
    name = next(n for n, p in policy.named_parameters() if p is w)
    saved = load_file(str(tmp_path / "ckpt" / "model.safetensors"))[name]
    assert torch.allclose(saved, torch.full_like(saved, 2.0)) and torch.all(w == 3.0)
    policy.adopt_average()
    assert torch.all(w == 2.0) and not policy.has_average

    last = train_policy(sim_train, tmp_path / "last", steps=8, batch_size=8, threads=1)
    avg = train_policy(sim_train, tmp_path / "avg", steps=8, batch_size=8, threads=1, options={"ema_power": 0.75})
    rec_last, rec_avg = (json.loads((d / "training.json").read_text()) for d in (last, avg))
    assert rec_last["weights"] == "last" and rec_avg["weights"] == "average"
    assert rec_last["loss_every_100"] == rec_avg["loss_every_100"]      # the average does not train
    a, b = (load_file(str(d / "model.safetensors")) for d in (last, avg))
    assert any(not torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(TacoError, match="ema_power"):
        train_policy(sim_train, tmp_path / "bad", steps=2, batch_size=8, threads=1, options={"ema_power": 0})
    assert not (tmp_path / "bad").exists()


def test_train_bad_inputs(sim_train, tmp_path):
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy

    res = cli("policy", "train", tmp_path / "missing", "-o", tmp_path / "out", "--steps", "2")
    assert res.returncode == 2 and res.stderr.strip().startswith("error:") and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
    unlabelled = Path(sim_train.root).parent / "sim"
    before = tree_digest(unlabelled)
    res = cli("policy", "train", unlabelled, "-o", tmp_path / "out", "--steps", "2")
    assert res.returncode == 2 and "error:" in res.stderr and "advantage" in res.stderr
    assert not (tmp_path / "out").exists() and tree_digest(unlabelled) == before
    assert not list(tmp_path.glob(".out*"))
    res = cli("policy", "train", sim_train.root, "-o", tmp_path / "out", "--steps", "2", "--lr", "0")
    assert res.returncode == 2 and res.stderr.strip().startswith("error:") and "--lr" in res.stderr
    assert not (tmp_path / "out").exists()
    (tmp_path / "exists").mkdir()
    with pytest.raises(TacoError, match="already exists"):
        train_policy(sim_train, tmp_path / "exists", steps=1)
    with pytest.raises(TacoError, match="guidance"):
        train_policy(sim_train, tmp_path / "o2", steps=1, guidance=0.5)
    with pytest.raises(TacoError, match="not a trained policy"):
        train_policy(sim_train, tmp_path / "o3", steps=1, init=tmp_path / "exists")
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()


def test_policy_eval_is_reproducible(sim_train, tmp_path):
    """The CLI in a fresh process and the Python API give the same result for the same seed, on
    held-out scenes (scene seeds >= 2**32, never a training scene). Without --size the CLI
    simulates at the policy's training image size (32 px here)."""
    from tacodata.policy import load_sim_policy, train_policy
    from tacodata.sim.deploy import evaluate

    pi = train_policy(sim_train, tmp_path / "pi", steps=20, batch_size=8, threads=1)
    res = cli("policy", "eval", pi, "--task", "wipe_whiteboard", "--episodes", "2", "--seed", "7",
              "--length", "20", "--threads", "1", "-o", tmp_path / "r.json")
    assert res.returncode == 0, res.stderr[-2000:]
    printed = json.loads(res.stdout)
    written = json.loads((tmp_path / "r.json").read_text())
    assert printed == written
    for key in ("success_rate", "wilson95", "task_score", "completion_steps", "per_episode", "seeds"):
        assert key in written
    assert len(written["per_episode"]) == 2 and all(s >= 2**32 for s in written["seeds"])
    again = evaluate("wipe_whiteboard", load_sim_policy(pi, seed=7), episodes=2, seed=7, size=32, length=20)
    assert again["per_episode"] == written["per_episode"] and again["task_score"] == written["task_score"]
    other = evaluate("wipe_whiteboard", load_sim_policy(pi, seed=8), episodes=2, seed=8, size=32, length=20)
    assert other["seeds"] != written["seeds"]
    # bad inputs: an existing result file, no thread, a directory that is not a policy
    res = cli("policy", "eval", pi, "--task", "wipe_whiteboard", "--episodes", "1", "-o", tmp_path / "r.json")
    assert res.returncode == 2 and res.stderr.startswith("error:") and "already exists" in res.stderr
    res = cli("policy", "eval", pi, "--task", "wipe_whiteboard", "--episodes", "1", "--threads", "0",
              "-o", tmp_path / "r0.json")
    assert res.returncode == 2 and res.stderr.startswith("error:") and "--threads" in res.stderr
    assert not (tmp_path / "r0.json").exists()
    res = cli("policy", "eval", tmp_path, "--task", "wipe_whiteboard", "--episodes", "1")
    assert res.returncode == 2 and res.stderr.startswith("error:") and "not a trained policy" in res.stderr
    # re-planning in contact: off as trained, set by --contact-steps; a bad value is refused
    assert written["contact_action_steps"] is None
    assert load_sim_policy(pi, contact_steps=2).config.contact_action_steps == 2
    assert load_sim_policy(pi, contact_steps=0).config.contact_action_steps is None
    res = cli("policy", "eval", pi, "--task", "wipe_whiteboard", "--episodes", "1", "--contact-steps", "-1",
              "-o", tmp_path / "rc.json")
    assert res.returncode == 2 and res.stderr.startswith("error:") and "--contact-steps" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "rc.json").exists()
    from tacodata.errors import TacoError

    with pytest.raises(TacoError, match="contact_action_steps must be in"):     # above the 4 actions per chunk
        load_sim_policy(pi, contact_steps=5)
    res = cli("policy", "train", sim_train.root, "-o", tmp_path / "pc", "--steps", "1", "--contact-steps", "5")
    assert res.returncode == 2 and res.stderr.startswith("error:") and "--contact-steps" in res.stderr
    assert not (tmp_path / "pc").exists()
    res = cli("policy", "train", sim_train.root, "-o", tmp_path / "pc", "--steps", "1", "--contact-steps", "2")
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((tmp_path / "pc" / "config.json").read_text())["contact_action_steps"] == 2


def test_a_policy_refuses_images_of_another_size(sim_train, tmp_path):
    """A CNN with a spatial softmax runs on any image size, so a policy trained at 32 px and
    deployed at 96 px would only score worse, silently. The adapter and the CLI refuse it."""
    from tacodata.errors import TacoError
    from tacodata.policy import load_sim_policy, train_policy
    from tacodata.sim.deploy import evaluate

    pi = train_policy(sim_train, tmp_path / "pi", steps=2, batch_size=8, threads=1)
    policy = load_sim_policy(pi)
    assert policy.image_size == (32, 32) and policy.deploy_size(None) == 32 and policy.deploy_size(32) == 32
    with pytest.raises(TacoError, match="trained on 32×32"):
        policy.deploy_size(48)
    with pytest.raises(TacoError, match="48×48 px; the policy was trained on 32×32"):
        evaluate("wipe_whiteboard", policy, episodes=1, seed=0, size=48, length=20)
    res = cli("policy", "eval", pi, "--task", "wipe_whiteboard", "--episodes", "1", "--size", "48",
              "-o", tmp_path / "r.json")
    assert res.returncode == 2 and res.stderr.startswith("error:") and len(res.stderr.strip().splitlines()) == 1
    assert "--size 48" in res.stderr and not (tmp_path / "r.json").exists()
    from tacodata.commands.sim import deploy  # `tacodata sim --policy` (in-process: one CLI start is enough)

    with pytest.raises(TacoError, match="--size 48"):
        deploy("wipe_whiteboard", pi, tmp_path / "d", rollouts=1, seed=0, size=48, length=20)
    assert not (tmp_path / "d").exists()


def _lerobot_train(root, out, *args, timeout=900):
    exe = Path(sys.executable).with_name("lerobot-train")
    return subprocess.run([str(exe), f"--dataset.root={root}", "--dataset.repo_id=local/x", "--policy.device=cpu",
                           "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
                           f"--output_dir={out}", *args], capture_output=True, text=True, env=ENV, timeout=timeout)


@pytest.mark.slow
def test_lerobot_train_learns_the_label(label_ds, tmp_path):
    """End to end through lerobot-train's own loop: the label it never passes to a policy still
    decides the trained policy's action."""
    res = _lerobot_train(label_ds.root, tmp_path / "run", "--policy.discover_packages_path=tacodata.policy",
                         "--policy.type=taco", "--policy.guidance=2.0", "--steps=400", "--batch_size=32",
                         "--save_freq=400", "--log_freq=100")
    assert res.returncode == 0, res.stderr[-3000:]
    from tacodata.policy.training import FrameBank

    policy, pre, post = _load(tmp_path / "run" / "checkpoints" / "last" / "pretrained_model")
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, extra = bank.batch(torch.arange(0, label_ds.num_frames, 3))
    batch = pre(obs)
    batch["frame_fraction"] = extra["frame_fraction"]
    noise = torch.randn(len(extra["frame_fraction"]), policy.config.chunk_size, 7,
                        generator=torch.Generator().manual_seed(0))
    pos = post(policy.predict_action_chunk(batch, noise=noise, label=1))[..., 0].mean().item()
    neg = post(policy.predict_action_chunk(batch, noise=noise, label=0, guidance=1.0))[..., 0].mean().item()
    assert pos > 0.2 and neg < -0.2, (pos, neg)


@pytest.mark.slow
def test_lerobot_train_warm_start_freezes_the_trunk(sim_train, tmp_path):
    """Warm start through lerobot-train: --policy.path with --policy.freeze_trunk=true (the plugin
    given at the top level, since lerobot passes every --policy.* argument to the saved config)."""
    from safetensors.torch import load_file

    from tacodata.policy import train_policy

    base = train_policy(sim_train, tmp_path / "pi0", steps=3, batch_size=8, threads=1)
    res = _lerobot_train(sim_train.root, tmp_path / "run", "--discover_packages_path=tacodata.policy",
                         f"--policy.path={base}", "--policy.freeze_trunk=true", "--steps=3", "--batch_size=4",
                         "--save_freq=3")
    assert res.returncode == 0, res.stderr[-3000:]
    w0 = load_file(base / "model.safetensors")
    w1 = load_file(tmp_path / "run" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert all(torch.equal(w0[k], w1[k]) for k in w0 if k.startswith("model.trunk."))
    assert any(not torch.equal(w0[k], w1[k]) for k in w0 if k.startswith("model.expert."))


def test_a_correction_continues_its_parents_frame_fraction(tmp_path):
    """An imagined correction anchored at frame 10 of a 20-frame episode: its frames sit at
    10/20, 11/20, ... of the task, in the CPU data path and in the lerobot-train lookup alike,
    while a real episode runs 0/20 .. 19/20."""
    import tacodata.dataset as td
    from tacodata import synthetic
    from tacodata.policy.configuration_taco import TacoConfig
    from tacodata.policy.modeling_taco import TacoPolicy, episode_clock
    from tacodata.policy.training import FrameBank, _metadata

    eps = []
    for i, (cols, task, side) in enumerate(synthetic.episodes(2, 1, length=20, size=32, seed=0)):
        if i < 2:
            eps.append(td.Episode(cols, task, {**side, "source": "demo", "outcome": "success", "failure_onset": -1}))
        else:   # the third becomes an 8-frame correction of episode 0 from its frame 10
            short = {k: v[:8] for k, v in cols.items()}
            eps.append(td.Episode(short, task, {"source": "imagined", "outcome": "unknown", "parent_episode": 0,
                                                "anchor_frame": 10}))
    ds = td.append_episodes(None, eps, tmp_path / "d", stage="synthetic", fps=10, features=synthetic.features(32),
                            robot_type="fr3", sidecars={"robot.json": synthetic.ROBOT_JSON})
    first, denom = episode_clock(ds)
    assert first.tolist() == [0, 0, 10] and denom.tolist() == [20, 20, 20]
    bank = FrameBank(ds, 32, 4, 2, use_advantage=False)
    frac = bank.fraction.numpy()
    np.testing.assert_allclose(frac[:20], np.arange(20) / 20)
    np.testing.assert_allclose(frac[40:], (10 + np.arange(8)) / 20)

    from lerobot.utils.feature_utils import dataset_to_policy_features

    cfg = TacoConfig(device="cpu", push_to_hub=False, use_advantage=False, use_time=True)
    feats = dataset_to_policy_features(_metadata(ds.root).features)
    cfg.output_features = {k: f for k, f in feats.items() if k == "action"}
    cfg.input_features = {k: f for k, f in feats.items() if k != "action"}
    policy = TacoPolicy(cfg, dataset_meta=_metadata(ds.root))
    batch = {"episode_index": torch.tensor([0, 2, 2]), "timestamp": torch.tensor([0.5, 0.0, 0.7])}
    np.testing.assert_allclose(policy._fraction(batch, training=True).numpy(), [5 / 20, 10 / 20, 17 / 20], rtol=1e-6)


def test_tactile_regularisation_options_are_checked_and_applied(label_ds, tmp_path):
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy

    with pytest.raises(TacoError, match="tactile_dropout"):
        train_policy(label_ds, tmp_path / "bad", steps=1, options={"tactile_dropout": 1.5})
    with pytest.raises(TacoError, match="unknown policy option"):
        train_policy(label_ds, tmp_path / "bad2", steps=1, options={"no_such": 1})
    out = train_policy(label_ds, tmp_path / "pi", steps=2, batch_size=8, threads=1,
                       options={"tactile_dropout": 1.0, "tactile_noise": 0.0})
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["tactile_dropout"] == 1.0 and cfg["tactile_noise"] == 0.0
    assert not (tmp_path / "bad").exists()


def test_post_training_sees_the_tactile_channel_whole(label_ds, tmp_path):
    """π₀ keeps the tactile regularisation; a warm start turns it off unless its options set it."""
    from tacodata.policy import train_policy
    from tacodata.policy.training import POST_TACTILE_DROPOUT, POST_TACTILE_NOISE

    pi0 = train_policy(label_ds, tmp_path / "pi0", steps=2, batch_size=8, threads=1)
    c0 = json.loads((pi0 / "config.json").read_text())
    assert c0["tactile_dropout"] == 0.5 and c0["tactile_noise"] == 0.3
    pi1 = train_policy(label_ds, tmp_path / "pi1", steps=2, batch_size=8, threads=1, init=pi0)
    c1 = json.loads((pi1 / "config.json").read_text())
    assert (c1["tactile_dropout"], c1["tactile_noise"]) == (POST_TACTILE_DROPOUT, POST_TACTILE_NOISE) == (0.0, 0.0)
    pi2 = train_policy(label_ds, tmp_path / "pi2", steps=2, batch_size=8, threads=1, init=pi0,
                       options={"tactile_dropout": 0.25})
    assert json.loads((pi2 / "config.json").read_text())["tactile_dropout"] == 0.25


def test_a_channel_constant_in_the_warm_start_stays_bounded(label_ds, tmp_path):
    """The expert's rotation actions are exactly 0, so their std is 0; lerobot divides by
    std + 1e-8, and a later 0.002 rad of noise became a 2e5 target that wrecked post-training.
    The statistics are floored (STD_FLOOR) when π₀ is built and again on a warm start."""
    import tacodata.dataset as td
    from tacodata.policy import train_policy
    from tacodata.policy.training import STD_FLOOR, floor_stats

    floored = floor_stats({"action": {"mean": np.zeros(3), "std": np.array([0.0, 1e-9, 0.5])},
                           "observation.images.front": {"std": np.zeros(3)}})
    assert floored["action"]["std"].tolist() == pytest.approx([STD_FLOOR, STD_FLOOR, 0.5])
    assert floored["observation.images.front"]["std"].tolist() == [0, 0, 0]

    # π₀ on data whose 4th action channel is constant 0, then post-training on data where it is not
    ds = td.open(label_ds.root)
    const = {"action": ds.column("action").copy()}
    const["action"][:, 3] = 0.0
    zero = td.with_columns(ds, const, tmp_path / "const", stage="test")
    pi0 = train_policy(zero, tmp_path / "pi0", steps=30, batch_size=16, threads=1)
    pi1 = train_policy(label_ds, tmp_path / "pi1", steps=30, batch_size=16, threads=1, init=pi0)
    policy, pre, post = _load(pi1)
    from tacodata.policy.training import FrameBank, _processor_stats

    assert _processor_stats(pre)["action"]["std"][3] >= STD_FLOOR
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, extra = bank.batch(torch.arange(0, 40))
    batch = pre({k: v for k, v in obs.items() if k not in ("action", "action_is_pad")})
    batch["frame_fraction"] = extra["frame_fraction"]
    a = post(policy.predict_action_chunk(batch))
    assert float(a.abs().max()) < 5.0      # unfloored: the post-trained outputs ran into the hundreds


def test_a_label_no_run_has_seen_is_the_null_label(label_ds, tmp_path):
    """π₀ sees only y = 1 (and the null label), so its y = 0 embedding was never trained: it is saved
    as the null label's, and the policy asked for y = 0 acts as the unconditional one. A
    post-training run on y = 0 data then trains that row."""
    from safetensors.torch import load_file

    import tacodata.dataset as td
    from tacodata.policy import train_policy
    from tacodata.policy.training import FrameBank

    ds = td.open(label_ds.root)
    ones = td.with_columns(ds, {"advantage": np.ones_like(ds.column("advantage"))}, tmp_path / "ones", stage="test")
    pi0 = train_policy(ones, tmp_path / "pi0", steps=20, batch_size=16, threads=1)
    emb = load_file(pi0 / "model.safetensors")["model.label_embed.weight"]
    assert torch.equal(emb[0], emb[2]) and not torch.equal(emb[1], emb[2])
    doc = json.loads((pi0 / "training.json").read_text())
    assert doc["labels_trained"] == [1] and doc["labels_set_to_null"] == [0]

    policy, pre, post = _load(pi0)
    assert policy.config.labels_trained == [1]
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, extra = bank.batch(torch.arange(0, 30))
    batch = pre({k: v for k, v in obs.items() if k not in ("action", "action_is_pad")})
    batch["frame_fraction"] = extra["frame_fraction"]
    noise = torch.randn(30, policy.config.chunk_size, 7, generator=torch.Generator().manual_seed(0))
    y0 = policy.predict_action_chunk(batch, noise=noise, label=0, guidance=1.0)
    null = policy.predict_action_chunk(batch, noise=noise, label=None)
    assert torch.equal(y0, null)

    pi1 = train_policy(label_ds, tmp_path / "pi1", steps=20, batch_size=16, threads=1, init=pi0)
    emb1 = load_file(pi1 / "model.safetensors")["model.label_embed.weight"]
    doc1 = json.loads((pi1 / "training.json").read_text())
    assert doc1["labels_trained"] == [0, 1] and doc1["labels_set_to_null"] == []
    assert not torch.equal(emb1[0], emb1[2])      # trained from the null label's start


def _refused(label_ds, tmp_path, option: str, value) -> None:
    """train_policy refuses a bad option value with an error naming it, and writes nothing."""
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy

    with pytest.raises(TacoError, match=option):
        train_policy(label_ds, tmp_path / "bad", steps=1, options={option: value})
    assert not (tmp_path / "bad").exists()


def _trained_with_a_batch(label_ds, tmp_path, n: int = 12):
    """(directory, policy, normalised batch of n frames) of a policy trained 20 steps on label_ds."""
    from tacodata.policy import train_policy
    from tacodata.policy.training import FrameBank

    out = train_policy(label_ds, tmp_path / "pi", steps=20, batch_size=8, threads=1)
    policy, pre, _ = _load(out)
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, _ = bank.batch(torch.arange(0, n))
    return out, policy, pre(obs)


def test_noise_scale_scales_the_flows_starting_noise(label_ds, tmp_path):
    """``noise_scale`` is the std of the inference noise: 0 makes the chunk the same for every
    generator, s gives exactly the chunk of s times the unit noise, and a negative one is refused."""
    _refused(label_ds, tmp_path, "noise_scale", -1.0)
    _, policy, batch = _trained_with_a_batch(label_ds, tmp_path)
    assert policy.config.noise_scale == 1.0

    def chunk(scale, seed):
        policy.config.noise_scale = scale
        policy.generator = torch.Generator().manual_seed(seed)
        return policy.predict_action_chunk(batch)

    assert torch.equal(chunk(0.0, 1), chunk(0.0, 2))
    assert not torch.allclose(chunk(1.0, 1), chunk(1.0, 2))
    unit = torch.randn(12, policy.config.chunk_size, 7, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(chunk(0.5, 3), policy.predict_action_chunk(batch, noise=0.5 * unit))


def test_tactile_input_is_clipped_where_the_training_data_never_went(label_ds, tmp_path):
    """A jam's torques reached the encoder at 30–80 standard deviations of the demos' and π₀ let
    go of the peg. With ``tactile_clip`` K every normalised tactile number beyond ±K reads as ±K:
    an input at 50 σ gives the chunk of one at K σ, and with the clip off it does not. A policy
    saved before the option existed loads with it off, so it acts as it was trained."""
    from tacodata.policy.configuration_taco import load_config

    _refused(label_ds, tmp_path, "tactile_clip", 0.0)
    out, policy, batch = _trained_with_a_batch(label_ds, tmp_path)
    assert policy.config.tactile_clip == 3.0
    noise = torch.randn(12, policy.config.chunk_size, 7, generator=torch.Generator().manual_seed(0))

    def chunk(z):
        b = dict(batch)
        b["observation.tactile"] = torch.full_like(batch["observation.tactile"], z)
        return policy.predict_action_chunk(b, noise=noise)

    assert torch.equal(chunk(50.0), chunk(3.0)) and torch.equal(chunk(-50.0), chunk(-3.0))
    assert not torch.allclose(chunk(3.0), chunk(1.0))          # inside ±K the input still counts
    policy.config.tactile_clip = None
    assert not torch.allclose(chunk(50.0), chunk(3.0))

    saved = json.loads((out / "config.json").read_text())
    assert saved["tactile_clip"] == 3.0 and load_config(out).tactile_clip == 3.0
    del saved["tactile_clip"]
    (out / "config.json").write_text(json.dumps(saved))
    assert load_config(out).tactile_clip is None


def test_label_lr_gives_the_label_embedding_its_own_rate(label_ds, tmp_path):
    """``label_lr`` puts c_y in its own AdamW group, and a warm start at POST_LR then moves c_y(0)
    away from the null label's copy further than the run without it (the same seed and data)."""
    from safetensors.torch import load_file

    import tacodata.dataset as td
    from tacodata.policy import train_policy
    from tacodata.policy.modeling_taco import TacoPolicy

    ds = td.open(label_ds.root)
    ones = td.with_columns(ds, {"advantage": np.ones_like(ds.column("advantage"))}, tmp_path / "ones", stage="test")
    pi0 = train_policy(ones, tmp_path / "pi0", steps=10, batch_size=16, threads=1)
    policy = TacoPolicy.from_pretrained(pi0)
    policy.config.label_lr = 0.05
    groups = policy.get_optim_params()
    assert [g.get("lr") for g in groups] == [None, 0.05]
    assert groups[1]["params"] == [policy.model.label_embed.weight]
    assert sum(len(g["params"]) for g in groups) == sum(1 for p in policy.parameters() if p.requires_grad)

    def moved(out, **opts):
        train_policy(label_ds, out, steps=15, batch_size=16, threads=1, init=pi0, options=opts)
        emb = load_file(out / "model.safetensors")["model.label_embed.weight"]
        return float((emb[0] - emb[2]).norm())

    slow, fast = moved(tmp_path / "slow"), moved(tmp_path / "fast", label_lr=0.05)
    assert fast > 5 * slow
    _refused(label_ds, tmp_path, "label_lr", 0.0)


def test_contact_action_steps_replan_while_the_fingertips_press(label_ds, tmp_path):
    """With ``contact_action_steps`` K the policy samples a new chunk after at most K actions while
    the press (left.fx + right.fx of the raw tactile, which the taco preprocessor adds in N before
    normalising) is above ``contact_force``, and keeps its ``n_action_steps`` otherwise. A policy
    saved without the press step gets it at load; without it the option is an error, not a no-op."""
    from tacodata.policy.configuration_taco import PRESS_KEY
    from tacodata.policy.processor_taco import TactilePressStep, with_press_step
    from tacodata.policy.sim_adapter import load_policy
    from tacodata.policy.training import FrameBank

    _refused(label_ds, tmp_path, "contact_action_steps", 0)
    _refused(label_ds, tmp_path, "contact_action_steps", 5)           # above n_action_steps = 4
    _refused(label_ds, tmp_path, "contact_force", float("nan"))
    _refused(label_ds, tmp_path, "contact_action_steps", 1.5)
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy

    with pytest.raises(TacoError, match="use_tactile"):
        train_policy(label_ds, tmp_path / "bad", steps=1, use_tactile=False, options={"contact_action_steps": 1})
    out = train_policy(label_ds, tmp_path / "pi", steps=5, batch_size=8, threads=1,     # 1.0: as K=V parses it
                       options={"contact_action_steps": 1.0, "contact_force": 4.0})
    saved = (out / "policy_preprocessor.json").read_text()
    assert "TactilePressStep" in saved
    policy, pre, _ = _load(out)
    assert policy.config.contact_action_steps == 1 and policy.config.contact_force == 4.0
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, _ = bank.batch(torch.arange(0, 1))
    raw = {k: (v[:, -1] if k == "observation.tactile" else v) for k, v in obs.items() if k.startswith("observation.")}

    def plans(press: float, every, pre=pre, actions: int = 8) -> int:
        policy.config.contact_action_steps = every
        policy.reset()
        calls = [0]
        inner = policy.predict_action_chunk

        def counted(*a, **k):
            calls[0] += 1
            return inner(*a, **k)

        policy.predict_action_chunk = counted
        try:
            for _ in range(actions):
                t = raw["observation.tactile"].clone()
                t[:, 0], t[:, 6] = press / 2, press / 2
                batch = pre({**raw, "observation.tactile": t})
                assert torch.allclose(batch[PRESS_KEY], torch.tensor([press]))    # in N, not normalised
                policy.select_action(batch)
        finally:
            del policy.predict_action_chunk
        return calls[0]

    assert plans(0.0, 1) == 2 and plans(3.9, 1) == 2           # below contact_force: every 4 actions
    assert plans(10.0, 1) == 8 and plans(10.0, 2) == 4         # pressing: every K
    assert plans(10.0, None) == 2                              # the option off

    # a preprocessor saved before the press step: the option refuses it; load_policy adds the step
    bare = type(pre)(steps=[s for s in pre.steps if not isinstance(s, TactilePressStep)], name=pre.name)
    policy.config.contact_action_steps = 1
    policy.reset()
    with pytest.raises(ValueError, match=PRESS_KEY):
        policy.select_action(bare(raw))
    assert plans(10.0, 1, pre=with_press_step(bare)) == 8
    assert sum(isinstance(s, TactilePressStep) for s in with_press_step(with_press_step(bare)).steps) == 1
    assert any(isinstance(s, TactilePressStep) for s in load_policy(out)[1].steps)


def test_contact_noise_scale_samples_the_chunks_planned_in_contact_at_its_own_std(label_ds, tmp_path):
    """``contact_noise_scale`` S: a chunk sampled while the press is above ``contact_force`` starts
    from noise of std S (the same draw of the generator scaled: the chunk of S times the unit
    noise), one sampled out of contact from ``noise_scale``'s; a bad value is refused."""
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy
    from tacodata.policy.training import FrameBank

    _refused(label_ds, tmp_path, "contact_noise_scale", -0.5)
    with pytest.raises(TacoError, match="use_tactile"):
        train_policy(label_ds, tmp_path / "bad", steps=1, use_tactile=False, options={"contact_noise_scale": 1.0})
    out = train_policy(label_ds, tmp_path / "pi", steps=5, batch_size=8, threads=1,
                       options={"noise_scale": 0.5, "contact_noise_scale": 1.0})
    policy, pre, _ = _load(out)
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, _ = bank.batch(torch.arange(0, 1))
    raw = {k: (v[:, -1] if k == "observation.tactile" else v) for k, v in obs.items() if k.startswith("observation.")}

    def first_action(press: float, seed: int = 4):
        t = raw["observation.tactile"].clone()
        t[:, 0], t[:, 6] = press / 2, press / 2
        batch = pre({**raw, "observation.tactile": t})
        policy.reset()
        policy.generator = torch.Generator().manual_seed(seed)
        return policy.select_action(batch), batch

    def chunk_at(batch, scale, seed: int = 4):
        b = {**batch, "observation.tactile": batch["observation.tactile"][:, None].expand(
            -1, policy.config.tactile_history, -1)}
        unit = torch.randn(1, policy.config.chunk_size, 7, generator=torch.Generator().manual_seed(seed))
        return policy.predict_action_chunk(b, noise=scale * unit)[:, 0]

    pressing, batch = first_action(10.0)
    assert torch.allclose(pressing, chunk_at(batch, 1.0), atol=1e-6)
    assert not torch.allclose(pressing, chunk_at(batch, 0.5), atol=1e-4)
    free, batch = first_action(0.0)
    assert torch.allclose(free, chunk_at(batch, 0.5), atol=1e-6)


def test_contact_z_weight_weights_the_z_loss_of_the_samples_in_contact(label_ds, tmp_path):
    """``contact_z_weight`` W: the flow loss of a training sample whose press (the window's latest
    frame, in N) is above ``contact_force`` counts its z action W times; other samples' losses and
    the other action dimensions are untouched (the same random draws, W = 1, 2, 3: linear in W on
    the samples in contact, equal elsewhere). Bad values and a policy without tactile are refused."""
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy
    from tacodata.policy.training import FrameBank

    _refused(label_ds, tmp_path, "contact_z_weight", 0.0)
    _refused(label_ds, tmp_path, "contact_z_weight", float("inf"))
    with pytest.raises(TacoError, match="use_tactile"):
        train_policy(label_ds, tmp_path / "bad", steps=1, use_tactile=False, options={"contact_z_weight": 5.0})
    out = train_policy(label_ds, tmp_path / "pi", steps=5, batch_size=8, threads=1, options={"contact_z_weight": 5.0})
    policy, pre, _ = _load(out)
    assert policy.config.contact_z_weight == 5.0
    bank = FrameBank(label_ds, policy.config.image_size, policy.config.chunk_size, policy.config.tactile_history,
                     use_advantage=True)
    obs, extra = bank.batch(torch.arange(0, 6))
    t = obs["observation.tactile"].clone()
    press = torch.tensor([0.0, 10.0, 2.0, 20.0, 0.0, 7.0])           # contact_force 3 N: samples 1, 3, 5
    t[:, -1, 0], t[:, -1, 6] = press / 2, press / 2
    batch = {**pre({**obs, "observation.tactile": t}), **extra}
    policy.train()

    def per_sample(w: float) -> torch.Tensor:
        policy.config.contact_z_weight = w
        torch.manual_seed(11)
        return policy.forward(batch, reduction="none")[0].detach()

    one, two, three = per_sample(1.0), per_sample(2.0), per_sample(3.0)
    contact = press > policy.config.contact_force
    assert torch.equal(one[~contact], two[~contact]) and torch.equal(one[~contact], three[~contact])
    assert (two[contact] > one[contact]).all()
    assert torch.allclose(three - one, 2 * (two - one), rtol=1e-4, atol=1e-7)
    del batch["observation.press"]
    with pytest.raises(ValueError, match="observation.press"):
        policy.forward(batch)


def test_tactile_to_expert_gives_the_tactile_features_to_the_action_expert(label_ds, tmp_path):
    """``tactile_to_expert``: c_f is an input of the action expert as well as its condition. The
    adaRMSNorm layers start as the identity (zero-init), so a fresh model's velocity ignores the
    tactile history without the option and depends on it with it; a trained policy with it saves,
    reloads and acts the same; a policy without tactile refuses it."""
    from tacodata.errors import TacoError
    from tacodata.policy import train_policy
    from tacodata.policy.modeling_taco import TacoModel

    with pytest.raises(TacoError, match="use_tactile"):
        train_policy(label_ds, tmp_path / "bad", steps=1, use_tactile=False, options={"tactile_to_expert": True})
    out = train_policy(label_ds, tmp_path / "pi", steps=5, batch_size=8, threads=1, options={"tactile_to_expert": True})
    policy, _, _ = _load(out)
    cfg = policy.config
    assert cfg.tactile_to_expert
    assert policy.model.expert.inp.in_features == cfg.chunk_size * 7 + cfg.prefix_dim + cfg.cond_dim
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, cfg.chunk_size, 7, generator=gen)
    z = torch.randn(2, cfg.prefix_dim, generator=gen)
    sigma = torch.rand(2, generator=gen)
    t1 = torch.randn(2, cfg.tactile_history, 12, generator=gen)
    t2 = t1 + 1.0
    for on in (False, True):
        cfg.tactile_to_expert = on
        torch.manual_seed(3)
        fresh = TacoModel(cfg, 1, 8, 12, 7).eval()
        with torch.no_grad():
            u1, u2 = (fresh.velocity(x, sigma, z, t, None) for t in (t1, t2))
        assert torch.equal(u1, u2) != on
    cfg.tactile_to_expert = True
    again, _, _ = _load(out)
    with torch.no_grad():
        assert torch.equal(policy.model.velocity(x, sigma, z, t1, None), again.model.velocity(x, sigma, z, t1, None))

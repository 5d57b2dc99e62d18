"""tacodata.sim.deploy and outcome-only rollouts: an arbitrary policy deployed through the
observation interface, recorded as a policy's rollouts (outcome only, ground truth in eval_*
fields) and evaluated on held-out seeds.

The policies here are scripted (no trained model can exist in a unit test): ``ExpertReplay``
replays the scripted expert's actions for the scenes it will be given, so it must succeed, and its
recorded episodes must equal the expert's demos of ``generate`` bit for bit.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from tacodata.errors import TacoError  # noqa: E402
from tacodata.sim.deploy import EVAL_SEED_BASE, SimPolicy, eval_seeds, evaluate, record, wilson  # noqa: E402
from tacodata.sim.episodes import simulate  # noqa: E402
from tacodata.sim.record import EVAL_TYPES, episode_seeds  # noqa: E402

from .conftest import (
    assert_user_error,
    cli,
    load_lerobot,  # noqa: E402
)

TASK, SIZE, LENGTH = "insert", 32, 30


class ExpertReplay:
    """Replays the expert's actions for a known sequence of scene seeds, one per reset()."""

    def __init__(self, scene_seeds, task=TASK, length=LENGTH):
        self.plans = [simulate(task, s, source="demo", render=False, length=length)[0]["action"] for s in scene_seeds]
        self.episode = -1
        self.seen = []

    def reset(self):
        self.episode += 1

    def act(self, obs):
        self.seen.append({k: (v.shape, v.dtype) if isinstance(v, np.ndarray) else v for k, v in obs.items()})
        return self.plans[self.episode][obs["frame_index"]]


class Idle:
    """Holds still with the gripper open: never succeeds."""

    def reset(self):
        pass

    def act(self, obs):
        return np.zeros(7, np.float32)


def test_the_protocol_is_what_the_policies_implement():
    assert isinstance(ExpertReplay([]), SimPolicy) and isinstance(Idle(), SimPolicy)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    seeds = [s for s, _ in episode_seeds(4, 3)]
    policy = ExpertReplay(seeds)
    ds = record(TASK, policy, tmp_path_factory.mktemp("deploy") / "rollouts", rollouts=3, seed=4, size=SIZE,
                length=LENGTH)
    return ds, policy


def test_record_writes_outcome_only_rollouts(recorded):
    ds, policy = recorded
    rows = ds.episodes_sidecar.to_pylist()
    assert [r["source"] for r in rows] == ["rollout"] * 3
    assert all(r["keyframes"] == [] and r["failure_onset"] == -1 for r in rows)
    assert all(r["outcome"] == "success" for r in rows)               # the expert, replayed
    assert all(len(r["eval_keyframes"]) == 2 and r["eval_failure_onset"] == -1 and r["eval_task_score"] == 1.0
               for r in rows)
    raw = ds.sidecar("episodes")
    for name, typ in EVAL_TYPES.items():
        assert raw.schema.field(name).type == typ
    assert ds.lineage["params"]["outcome_only"] and ds.lineage["params"]["policy"] == "ExpertReplay"
    # the policy saw the documented observation
    first = policy.seen[0]
    assert first["observation.images.front"] == ((SIZE, SIZE, 3), np.uint8)
    assert first["observation.state"] == ((8,), np.float32) and first["observation.tactile"] == ((12,), np.float32)
    assert first["task"] == ds.tasks[0] and first["episode_length"] == LENGTH
    assert [o["frame_index"] for o in policy.seen[:LENGTH]] == list(range(LENGTH))


def test_deployed_expert_reproduces_the_generated_demos(recorded, tmp_path):
    """record(seed) plays the training scenes of generate(seed): replaying the expert there gives
    the same episodes, bit for bit."""
    from tacodata.sim import generate

    ds, _ = recorded
    demos = generate(TASK, tmp_path / "demos", demos=3, rollouts=0, seed=4, size=SIZE, length=LENGTH,
                     workers=1, progress=False)
    for name in ("observation.sim_state", "observation.tactile", "observation.state", "action"):
        assert np.array_equal(ds.column(name), demos.column(name)), name
    assert [r["eval_keyframes"] for r in ds.episodes_sidecar.to_pylist()] == [
        r["keyframes"] for r in demos.episodes_sidecar.to_pylist()]


def test_outcome_only_rollouts_load_in_lerobot(recorded):
    ds, _ = recorded
    lr = load_lerobot(ds.root)
    assert lr.num_episodes == 3 and len(lr) == 3 * LENGTH
    assert np.allclose(lr[40]["action"].numpy(), ds.column("action")[40])


def test_generate_outcome_only(tmp_path):
    from tacodata.sim import generate

    ds = generate(TASK, tmp_path / "oo", demos=0, rollouts=2, seed=9, size=SIZE, length=LENGTH, workers=1,
                  progress=False, outcome_only=True)
    full = generate(TASK, tmp_path / "full", demos=0, rollouts=2, seed=9, size=SIZE, length=LENGTH, workers=1,
                    progress=False)
    assert np.array_equal(ds.column("observation.sim_state"), full.column("observation.sim_state"))
    for oo, gt in zip(ds.episodes_sidecar.to_pylist(), full.episodes_sidecar.to_pylist(), strict=True):
        assert oo["source"] == "rollout" and oo["keyframes"] == [] and oo["failure_onset"] == -1
        assert "keyframe_values" not in oo
        assert oo["outcome"] == gt["outcome"]
        assert oo["eval_keyframes"] == gt["keyframes"] and oo["eval_keyframe_values"] == gt["keyframe_values"]
        assert oo["eval_failure_onset"] == gt["failure_onset"] and 0 <= oo["eval_task_score"] <= 1
    with pytest.raises(TacoError, match="outcome-only records policy rollouts only"):
        generate(TASK, tmp_path / "bad", demos=1, rollouts=1, outcome_only=True, progress=False)
    assert not (tmp_path / "bad").exists()


def test_no_stage_reads_the_evaluation_fields():
    """Only the simulator (which writes them) and the sidecar's type table (which types them, so they
    survive a rewrite) name the eval_* fields; no stage, model or command does."""
    from tacodata.dataset.sidecar import OPTIONAL_TYPES

    assert all(OPTIONAL_TYPES[f] == t for f, t in EVAL_TYPES.items())
    root = Path(__file__).resolve().parents[1] / "tacodata"
    table = root / "dataset" / "sidecar.py"
    readers = [p for p in root.rglob("*.py") if "sim" not in p.relative_to(root).parts and p != table
               and any(f in p.read_text() for f in EVAL_TYPES)]
    assert not readers, readers


def test_evaluate_is_reproducible_and_never_uses_a_training_seed():
    seeds = eval_seeds(0, 2)
    training = {s for base in range(5) for s, _ in episode_seeds(base, 50)}
    assert all(s >= EVAL_SEED_BASE for s in seeds) and not training & set(seeds)
    assert max(training) < EVAL_SEED_BASE

    res = evaluate(TASK, ExpertReplay(seeds), episodes=2, seed=0, size=SIZE, length=LENGTH)
    again = evaluate(TASK, ExpertReplay(seeds), episodes=2, seed=0, size=SIZE, length=LENGTH)
    assert res == again
    assert res["seeds"] == seeds and res["success_rate"] == 1.0 and res["task_score"] == 1.0
    assert res["wilson95"] == wilson(2, 2) and res["wilson95"][1] == 1.0 and res["wilson95"][0] < 1.0
    assert 0 < res["completion_steps"] < LENGTH
    assert [r["outcome"] for r in res["per_episode"]] == ["success", "success"]

    idle = evaluate(TASK, Idle(), episodes=2, seed=0, size=SIZE, length=LENGTH)
    assert idle["success_rate"] == 0.0 and idle["task_score"] == 0.0 and idle["completion_steps"] is None
    assert idle["wilson95"][0] == 0.0 and 0 < idle["wilson95"][1] < 1


def test_wilson_interval():
    lo, hi = wilson(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)


@pytest.mark.parametrize("policy, kwargs, needle", [
    (Idle(), {"episodes": 0}, "at least one episode"),
    (object(), {"episodes": 1}, "reset\\(\\) and act\\(obs\\)"),
    (Idle(), {"episodes": 1, "size": 8}, "--size"),
])
def test_evaluate_refuses_bad_input(policy, kwargs, needle):
    with pytest.raises(TacoError, match=needle):
        evaluate(TASK, policy, seed=0, **kwargs)


def test_a_bad_action_is_a_clear_error(tmp_path):
    class Wrong(Idle):
        def act(self, obs):
            return np.zeros(6)

    with pytest.raises(TacoError, match="shape \\(6,\\)"):
        record(TASK, Wrong(), tmp_path / "r", rollouts=1, size=SIZE, length=LENGTH)
    assert not (tmp_path / "r").exists()


def test_cli_policy_and_outcome_only_errors_are_one_line(tmp_path):
    cases = ((["sim", TASK, "-o", tmp_path / "a", "--policy", tmp_path / "missing", "--rollouts", "2"],
              "not a directory"),
             (["sim", TASK, "-o", tmp_path / "a", "--outcome-only", "--demos", "2"], "outcome-only"),
             (["sim", TASK, "-o", tmp_path / "a", "--policy", tmp_path, "--demos", "1"], "rollouts only"))
    for args, needle in cases:
        assert_user_error(cli(*args, timeout=120), needle)
    assert not (tmp_path / "a").exists()


@pytest.mark.slow
def test_cli_deploys_a_trained_policy(tmp_path):
    """tacodata sim --policy DIR with a real (tiny, 3-step) policy from tacodata.policy."""
    pytest.importorskip("torch")
    from tacodata.policy import train_policy
    from tacodata.sim import generate
    from tacodata.stages.label import label

    ds = generate("wipe_whiteboard", tmp_path / "sim", demos=1, rollouts=1, seed=3, size=32, length=20,
                  workers=1, progress=False)
    pi = train_policy(label(ds, out=tmp_path / "train", onsets="annotated"), tmp_path / "pi", steps=3, batch_size=8,
                      threads=1)
    out = tmp_path / "rollouts"
    res = subprocess.run([sys.executable, "-m", "tacodata.cli", "sim", "wipe_whiteboard", "--policy", str(pi),
                          "--rollouts", "2", "--length", "20", "-o", str(out)],   # --size: the policy's
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    import tacodata.dataset as td

    got = td.open(out)
    rows = got.episodes_sidecar.to_pylist()
    assert got.num_episodes == 2 and all(r["source"] == "rollout" and r["keyframes"] == [] for r in rows)
    assert got.lineage["params"]["outcome_only"] and "eval_task_score" in rows[0]
    assert got.features["observation.images.front"]["shape"][:2] == [32, 32]

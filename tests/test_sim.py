"""tacodata.sim: physical facts on short simulated episodes, exact restore, and the dataset that
``tacodata sim`` writes (loaded with lerobot's own loader)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MUJOCO_GL", "egl")

from tacodata.errors import TacoError  # noqa: E402
from tacodata.sim import lateral_force, normal_force, restore  # noqa: E402
from tacodata.sim.env import WIPE_THRESHOLD, phase_frames  # noqa: E402
from tacodata.sim.episodes import simulate  # noqa: E402
from tacodata.sim.record import episode_seeds  # noqa: E402

from .conftest import (
    assert_user_error,
    cli,
    load_lerobot,  # noqa: E402
)

TASKS = ("wipe_whiteboard", "insert")
N_DEMOS, N_ROLLOUTS = 6, 12


@pytest.fixture(scope="module")
def physics():
    """Per task: demos and rollouts simulated without rendering (physics only, fast)."""
    out = {}
    for task in TASKS:
        seeds = episode_seeds(11, N_ROLLOUTS)
        out[task] = {
            src: [simulate(task, s, source=src, render=False, policy_seed=p) for s, p in seeds[:n]]
            for src, n in (("demo", N_DEMOS), ("rollout", N_ROLLOUTS))
        }
    return out


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_most_seeds(physics, task):
    outcomes = [side["outcome"] for _, side, _ in physics[task]["demo"]]
    assert outcomes.count("success") >= N_DEMOS - 1, outcomes


@pytest.mark.parametrize("task", TASKS)
def test_base_policy_fails_on_some_seeds_not_all(physics, task):
    fails = [side["outcome"] for _, side, _ in physics[task]["rollout"]].count("failure")
    assert 2 <= fails <= N_ROLLOUTS - 2, fails


@pytest.mark.parametrize("task", TASKS)
def test_keyframes_and_onsets_are_consistent(physics, task):
    for cols, side, mets in physics[task]["demo"] + physics[task]["rollout"]:
        n = len(cols["action"])
        ks = side["keyframes"]
        assert all(0 < a < b < n for a, b in zip(ks, ks[1:], strict=False)) and all(0 <= k < n for k in ks)
        vals = side["keyframe_values"]
        assert len(vals) == len(ks) and all(0 < v <= 1 for v in vals) and vals == sorted(vals)
        if side["outcome"] == "success":
            assert len(ks) == 2 and side["failure_onset"] == -1 and vals == [0.5, 1.0]
            assert mets[ks[0]]["grasped"]
        else:
            # the completed subtask, then the true partial progress reached at the onset
            onset = side["failure_onset"]
            assert len(ks) <= 2 and (not ks or ks[-1] <= onset < n)
            if len(ks) == 2:
                assert ks[1] == onset and 0.5 < vals[1] < 1.0


@pytest.mark.parametrize("task", TASKS)
def test_oracle_finds_the_failure_onsets_of_simulated_failures(physics, task):
    """The annotated target rises up to the onset and stalls there, so the stall rule's first
    hit t* lies one window before the onset (FPL 1 at the anchor's and the recipes' windows);
    with completion frames only (the old keyframes) it fires right after the grasp."""
    from tacodata.sim.episodes import judge
    from tacodata.stages.annotate import progress_target
    from tacodata.stages.metrics import detected_onset, fpl

    fails = [(c, s, m) for c, s, m in physics[task]["rollout"] if s["outcome"] == "failure"]
    assert fails
    targets = [progress_target(len(c["action"]), s["keyframes"], s["keyframe_values"], "failure",
                               s["failure_onset"]) for c, s, _ in fails]
    onsets = [s["failure_onset"] for _, s, _ in fails]
    for window in (5, 3):
        assert fpl(targets, onsets, window=window, eps=0.01, tolerance=5) == 1.0
        assert [detected_onset(t, window, 0.01) for t in targets] == [o - window for o in onsets]
    old = [judge(task, m, len(c["action"]), keyframes="subtasks") for c, _, m in fails]
    assert all("keyframe_values" not in o for o in old)
    flat = [progress_target(len(c["action"]), o["keyframes"], [0.5] * len(o["keyframes"]), "failure",
                            o["failure_onset"]) for (c, _, _), o in zip(fails, old, strict=True)]
    assert fpl(flat, onsets, window=5, eps=0.01, tolerance=5) < 0.5


def test_progress_truth_rises_while_the_task_progresses(physics):
    from tacodata.sim.episodes import progress_truth

    for task in TASKS:
        for _, side, mets in physics[task]["demo"] + physics[task]["rollout"]:
            p = progress_truth(task, mets)
            assert (np.diff(p) >= 0).all() and p[0] == 0
            if side["outcome"] == "success":
                assert p[-1] > 0.99
            else:
                onset = side["failure_onset"]
                assert p[onset] < 1.0 and p[onset] > p[max(side["keyframes"][0], 1)]


def test_failure_onset_is_the_contact_transition(physics):
    for _, side, mets in physics["wipe_whiteboard"]["rollout"]:
        if side["outcome"] == "failure" and side["keyframes"]:
            # the first frame of the wipe where the eraser presses below the fading threshold
            assert mets[side["failure_onset"]]["normal_force"] < WIPE_THRESHOLD
    for _, side, mets in physics["insert"]["rollout"]:
        if side["outcome"] == "failure" and side["keyframes"]:
            t = side["failure_onset"]
            assert mets[t]["contact"] and not any(m["contact"] for m in mets[side["keyframes"][0]:t])


def test_tactile_sees_the_grasp(physics):
    for task in TASKS:
        cols, side, _ = physics[task]["demo"][0]
        tac = cols["observation.tactile"]
        assert np.abs(tac[:5]).max() < 1.0                      # free motion: only the pads' weight
        k1 = side["keyframes"][0]
        assert (tac[k1:, 2] > 5).all() and (tac[k1:, 8] > 5).all()   # both pads squeeze (normal, N)


def _wipe_phase_force(cols):
    tac = cols["observation.tactile"]
    ph = phase_frames("wipe_whiteboard", len(tac))
    return float(normal_force(tac[ph["press"]:ph["wipe_end"] + 1]).mean())


def test_failed_wipe_presses_less_than_successful(physics):
    runs = physics["wipe_whiteboard"]["rollout"] + physics["wipe_whiteboard"]["demo"]
    fail = [_wipe_phase_force(c) for c, s, _ in runs if s["outcome"] == "failure"]
    ok = [_wipe_phase_force(c) for c, s, _ in runs if s["outcome"] == "success"]
    assert fail and ok
    assert np.mean(fail) < 0.6 * np.mean(ok), (fail, ok)
    assert np.mean(ok) > WIPE_THRESHOLD


def test_insert_failures_show_larger_lateral_force(physics):
    runs = physics["insert"]["rollout"] + physics["insert"]["demo"]

    def lateral(cols, mets):
        contact = np.array([m["contact"] for m in mets])
        return float(lateral_force(cols["observation.tactile"][contact]).mean()) if contact.any() else 0.0

    fail = [lateral(c, m) for c, s, m in runs if s["outcome"] == "failure"]
    ok = [lateral(c, m) for c, s, m in runs if s["outcome"] == "success"]
    assert fail and ok
    assert np.mean(fail) > 1.5 * np.mean(ok), (fail, ok)


@pytest.mark.parametrize("task", TASKS)
def test_restoring_a_stored_state_reproduces_the_following_frames(task):
    s, p = episode_seeds(3, 1)[0]
    cols, side, _ = simulate(task, s, source="rollout", size=40, policy_seed=p)
    t0 = phase_frames(task, len(cols["action"]))["grasp_closed"] + 10     # holding the object, near contact
    env = restore(task, cols["observation.sim_state"][t0], size=40)
    for t in range(t0, t0 + 10):
        assert np.array_equal(env.get_state(), cols["observation.sim_state"][t])
        assert np.array_equal(env.render(), cols["observation.images.front"][t])
        assert np.allclose(env.tactile(), cols["observation.tactile"][t], atol=1e-4)
        assert np.allclose(env.state(), cols["observation.state"][t], atol=1e-6)
        env.step(cols["action"][t])
    # and a different action gives a different next frame (the check above can fail)
    env = restore(task, cols["observation.sim_state"][t0], size=40)
    env.step(cols["action"][t0] + np.array([0, 0, 0.02, 0, 0, 0, 0], np.float32))
    assert not np.array_equal(env.get_state(), cols["observation.sim_state"][t0 + 1])


def test_expert_recovers_a_failed_wipe_from_its_onset(physics):
    """What a simulator-based generator does: restore an anchor frame, roll the expert out."""
    from tacodata.sim.episodes import SUCCESS_ERASED

    failed = [(c, s) for c, s, _ in physics["wipe_whiteboard"]["rollout"]
              if s["outcome"] == "failure" and s["keyframes"]]
    recovered = 0
    for cols, side in failed:
        env = restore("wipe_whiteboard", cols["observation.sim_state"][side["failure_onset"]], render=False)
        while env.t < env.length - 1:
            env.step(env.expert_action())
        recovered += env.metrics()["erased"] >= SUCCESS_ERASED
    assert failed and recovered >= 1


@pytest.fixture(scope="module")
def sim_ds(tmp_path_factory):
    from tacodata.sim import generate

    return generate("insert", tmp_path_factory.mktemp("sim") / "ds", demos=1, rollouts=2, seed=5, size=32,
                    length=30, workers=2, progress=False)


def test_generate_writes_the_contract(sim_ds):
    ds = sim_ds
    assert ds.fps == 10 and ds.num_episodes == 3 and ds.num_frames == 90
    f = ds.features
    assert f["observation.images.front"]["dtype"] == "video" and f["observation.images.front"]["shape"] == [32, 32, 3]
    assert f["observation.tactile"]["dtype"] == "float32" and f["observation.tactile"]["shape"] == [12]
    assert f["observation.tactile"]["names"][:3] == ["left.fx", "left.fy", "left.fz"]
    assert f["observation.tactile"]["names"][6] == "right.fx"
    assert f["observation.state"]["shape"] == [8] and f["action"]["shape"] == [7]
    assert f["observation.sim_state"]["dtype"] == "float64"
    assert ds.robot["action_space"] == "delta_ee" and ds.robot["rotation"] == "euler_xyz"
    assert ds.robot["workspace"]["min"][2] == 0.0 and ds.robot["workspace"]["max"][0] == 0.8
    import pyarrow as pa

    from tacodata.dataset.sidecar import BASE_SCHEMA

    raw = ds.sidecar("episodes")                      # the parquet file itself, CONTRACT §2 types
    assert raw.schema.equals(BASE_SCHEMA.append(pa.field("keyframe_values", pa.list_(pa.float64())))), raw.schema
    side = ds.episodes_sidecar.to_pylist()
    assert [r["source"] for r in side] == ["demo", "rollout", "rollout"]
    assert [r["episode_index"] for r in side] == [0, 1, 2]
    for r in side:
        assert r["outcome"] in ("success", "failure")
        assert (r["failure_onset"] == -1) == (r["outcome"] == "success")
    assert "insert" in ds.tasks[0]
    assert ds.lineage["stage"] == "sim" and ds.lineage["params"]["seed"] == 5
    frames = ds.frames(0)
    assert frames.shape == (30, 32, 32, 3) and frames.std() > 5


def test_dataset_loads_in_lerobot(sim_ds):
    lr = load_lerobot(sim_ds.root)
    assert lr.num_episodes == 3 and len(lr) == 90
    item = lr[45]
    assert tuple(item["observation.tactile"].shape) == (12,)
    assert tuple(item["observation.images.front"].shape) == (3, 32, 32)
    assert tuple(item["observation.sim_state"].shape) == (sim_ds.features["observation.sim_state"]["shape"][0],)
    assert np.allclose(item["observation.tactile"].numpy(), sim_ds.column("observation.tactile")[45])


def test_stored_sim_state_restores_the_next_frame(sim_ds):
    from tacodata.sim import restore_frame
    from tacodata.sim.env import euler_to_mat

    states, actions = sim_ds.column("observation.sim_state"), sim_ds.column("action")
    sl = sim_ds.episode_slice(1)
    env = restore_frame(sim_ds, sl.start + 12)
    assert env.task == "insert" and env.size == 32 and env.t == 12
    assert np.abs(env.render().astype(int) - sim_ds.frames(1)[12]).mean() < 8     # vs the AV1-decoded frame
    for t in range(sl.start + 5, sl.stop - 1, 6):
        env = restore("insert", states[t], render=False)
        before = env.commanded_pose()
        env.step(actions[t])
        assert np.array_equal(env.get_state(), states[t + 1])
        # the action is the increment of the commanded pose (CONTRACT §2, delta_ee, euler_xyz, base frame)
        after = env.commanded_pose()
        a = actions[t].astype(np.float64)
        assert np.allclose(after[:3, 3], np.clip(before[:3, 3] + a[:3], *env_workspace()), atol=1e-9)
        assert np.allclose(after[:3, :3], euler_to_mat(a[3:6]) @ before[:3, :3], atol=1e-9)


def env_workspace():
    from tacodata.sim.env import WORKSPACE

    return WORKSPACE


def test_generate_is_deterministic_whatever_the_workers(sim_ds, tmp_path):
    from tacodata.sim import generate

    again = generate("insert", tmp_path / "again", demos=1, rollouts=2, seed=5, size=32, length=30,
                     workers=1, progress=False)
    for name in ("observation.tactile", "observation.state", "action", "observation.sim_state"):
        assert np.array_equal(again.column(name), sim_ds.column(name)), name
    assert again.episodes_sidecar.to_pylist() == sim_ds.episodes_sidecar.to_pylist()


@pytest.mark.parametrize("kwargs, needle", [
    ({"task": "fold_laundry"}, "unknown task"),
    ({"demos": 0, "rollouts": 0}, "at least one episode"),
    ({"size": 4}, "--size"),
    ({"length": 5}, "--length"),
])
def test_bad_arguments_are_clear_errors(tmp_path, kwargs, needle):
    from tacodata.sim import generate

    args = {"task": "insert", "demos": 1, "rollouts": 0, "size": 32, **kwargs}
    with pytest.raises(TacoError, match=needle):
        generate(args.pop("task"), tmp_path / "out", **args, progress=False)
    assert not (tmp_path / "out").exists()


def test_restore_frame_refuses_a_dataset_without_sim_state(lerobot_ds):
    import tacodata.dataset as td
    from tacodata.sim import restore_frame

    with pytest.raises(TacoError, match="not a simulator dataset"):
        restore_frame(td.open(lerobot_ds), 0)


def test_restore_refuses_a_wrong_state():
    with pytest.raises(TacoError, match="state"):
        restore("insert", np.zeros(5), render=False)
    with pytest.raises(TacoError, match="unknown task"):
        restore("nope", np.zeros(5), render=False)


def test_cli_errors_are_one_line_and_exit_2(tmp_path):
    (tmp_path / "exists").mkdir()
    for args, needle in ((["sim", "nope", "-o", tmp_path / "a"], "unknown task"),
                         (["sim", "insert", "-o", tmp_path / "exists"], "already exists")):
        assert_user_error(cli(*args, timeout=120), needle)
    assert not (tmp_path / "a").exists()


@settings(max_examples=100, deadline=None)
@given(e=st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1)))
def test_euler_xyz_is_extrinsic_and_round_trips(e):
    import pinocchio as pin

    from tacodata.sim.env import euler_to_mat, mat_to_euler

    r = euler_to_mat(np.array(e))
    # Pinocchio's roll-pitch-yaw is Rz(yaw) Ry(pitch) Rx(roll): extrinsic x, then y, then z
    assert np.allclose(r, pin.rpy.rpyToMatrix(*e))
    assert np.allclose(euler_to_mat(mat_to_euler(r)), r, atol=1e-9)


def test_previews_show_each_episode(sim_ds, tmp_path):
    from PIL import Image

    from tacodata.commands.sim import write_previews

    write_previews(sim_ds, "insert", tmp_path / "prev")
    files = sorted(p.name for p in (tmp_path / "prev").iterdir())
    rows = sim_ds.episodes_sidecar.to_pylist()
    assert files == [f"episode_{i:03d}_{r['source']}_{r['outcome']}.png" for i, r in enumerate(rows)]
    im = np.asarray(Image.open(tmp_path / "prev" / files[0]))
    assert im.shape[1] == 6 * 160 and im[:160].std() > 10       # six frames on top, not blank


def _demo_joint_acceleration(task, seed, schedule):
    """Peak |second difference| of the recorded joint angles (rad/s^2 at 10 fps) of one demo."""
    import tacodata.sim.env as env_mod
    from tacodata.sim.episodes import record_episode

    with env_mod.SimEnv(task, render=False) as env:
        env.reset(seed, None, schedule=schedule)
        cols, side, _ = record_episode(env, lambda obs: env.expert_action(), source="demo", render=False)
    q = cols["observation.state"][:, :7].astype(float)
    return float(np.abs(np.diff(q, 2, axis=0)).max() * env_mod.FPS ** 2), side["outcome"]


@pytest.mark.parametrize("task", ["wipe_whiteboard", "insert"])
def test_smooth_schedule_keeps_the_fr3_joint_acceleration_limit(task):
    """The default (smooth) expert stays below the FR3's 10 rad/s^2 with margin and still succeeds;
    the linear schedule of earlier datasets, still reachable, does not (its waypoint corners)."""
    seed = episode_seeds(0, 1)[0][0]
    smooth, ok_smooth = _demo_joint_acceleration(task, seed, "smooth")
    linear, ok_linear = _demo_joint_acceleration(task, seed, "linear")
    assert ok_smooth == ok_linear == "success"
    assert smooth < 7.5 < 10.0 < linear


def test_a_restored_state_keeps_its_schedule():
    """A state recorded under the linear schedule continues under it (earlier datasets reproduce)."""
    import tacodata.sim.env as env_mod

    with env_mod.SimEnv("insert", render=False) as env:
        env.reset(3, None, schedule="linear")
        for _ in range(10):
            env.step(env.expert_action())
        state, nxt = env.get_state(), env.expert_action()
    again = restore("insert", state, render=False)
    assert again.ud[env_mod.U_PARAMS][env_mod.P_SCHEDULE] == env_mod.SCHEDULES["linear"]
    np.testing.assert_array_equal(again.expert_action(), nxt)
    with pytest.raises(TacoError, match="schedule"):
        again.reset(3, None, schedule="cubic")

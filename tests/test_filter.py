"""calibrate and filter: constructed candidates pass or fail each check for the right reason."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tacodata.dataset as td
from tacodata import synthetic
from tacodata.errors import NothingKept
from tacodata.robot import FR3_HOME, fk
from tacodata.stages.calibrate import bounds_kernel, calibrate
from tacodata.stages.filter import (
    Code,
    FilterStats,
    KinematicCheck,
    Workspace,
    commanded_poses,
    filter_candidates,
    gripper_opening,
    select,
    tactile_reason,
)

from .conftest import assert_user_error
from .conftest import cli as run

T = 13
SIZE = 32


def gentle(rng, n=T):
    a = np.zeros((n, 7), np.float32)
    a[:, :3] = rng.normal(0, 0.002, (n, 3))
    a[:, 3:6] = rng.normal(0, 0.004, (n, 3))
    return a


def candidate(action, *, tactile=None, progress_end=0.8, seed=0, parent=2, frame=5):
    rng = np.random.default_rng(seed)
    cols, _, _ = next(synthetic.episodes(1, 0, length=T, size=SIZE, seed=seed))
    cols["action"] = np.asarray(action, np.float32)
    cols["observation.tactile"] = (np.asarray(tactile, np.float32) if tactile is not None
                                   else rng.normal(0, 0.3, (T, 12)).astype(np.float32))
    cols["progress_pred"] = np.linspace(0.3, progress_end, T).astype(np.float32)
    side = {"source": "imagined", "parent_episode": parent, "anchor_frame": frame, "seed": seed,
            "anchor_progress": 0.3, "anchor_state": [*FR3_HOME.tolist(), 0.04]}
    return td.Episode(cols, "wipe", side)


def write(tmp_path, episodes, name="cands"):
    feats = {**synthetic.features(SIZE), "progress_pred": {"dtype": "float32", "shape": [1], "names": None}}
    return td.append_episodes(None, episodes, tmp_path / name, stage="imagine", fps=10, features=feats,
                              robot_type="fr3", allow_nonfinite=True, sidecars={"robot.json": synthetic.ROBOT_JSON})


BOUNDS = {"channels": synthetic.TACTILE_NAMES, "min": [-5.0] * 12, "max": [20.0] * 12, "max_change": [4.0] * 12}


# ---- kernels -------------------------------------------------------------------------------------------
def test_commanded_poses_integrate_deltas():
    start = fk(FR3_HOME)
    a = np.zeros((4, 7))
    a[:, 0] = 0.01
    a[1, 5] = 0.1  # +0.1 rad about base z between frames 1 and 2
    poses = commanded_poses(start, a)
    np.testing.assert_allclose(poses[:, 0, 3] - start[0, 3], [0, 0.01, 0.02, 0.03])
    rz = np.array([[np.cos(0.1), -np.sin(0.1), 0], [np.sin(0.1), np.cos(0.1), 0], [0, 0, 1]])
    np.testing.assert_allclose(poses[2, :3, :3], rz @ start[:3, :3], atol=1e-12)
    np.testing.assert_allclose(poses[3, :3, :3], poses[2, :3, :3])


def test_ik_tracks_a_gentle_trajectory_to_tolerance():
    chk = KinematicCheck(fps=10)
    a = gentle(np.random.default_rng(1), 30)
    reason, qs = chk.check(FR3_HOME, a)
    assert reason is None
    poses = commanded_poses(fk(FR3_HOME), a)
    for s in (5, 17, 29):
        assert np.linalg.norm(fk(qs[s])[:3, 3] - poses[s, :3, 3]) < 1e-3
    # continuity: warm-started solutions move little between frames
    assert np.abs(np.diff(qs, axis=0)).max() < 0.1


@pytest.mark.parametrize(("make", "expected"), [
    (lambda a: a.__setitem__((slice(0, 2), 1), 0.2), "joint velocity"),         # 2 m/s sideways
    (lambda a: a.__setitem__((slice(None), 2), -0.05), "workspace: commanded TCP z"),  # down through z_min
    (lambda a: a.__setitem__((slice(None), 0), 0.08), "unreachable"),           # out of reach
    (lambda a: a.__setitem__((slice(6, 7), 1), 0.08), "joint acceleration"),    # one jolt
    (lambda a: a.__setitem__((slice(0, 2), 1), 0.2), "tcp acceleration"),       # 0 → 2 m/s in 0.1 s: 20 m/s²
    (lambda a: a.__setitem__((slice(None), 5), 0.3), "tcp velocity: rotation 3.00 rad/s"),  # > 2.5 rad/s
])
def test_kinematic_failures_name_the_check(make, expected):
    a = np.zeros((T, 7))
    make(a)
    ws = (Workspace.parse("-5,5,-5,5,0.3,5") if expected.startswith("workspace") else
          Workspace.parse("-5,5,-5,5,-5,5"))
    # the joint checks behind the Cartesian ones (the same motions exceed both)
    cartesian = expected.startswith(("tcp", "workspace"))
    reason, _ = KinematicCheck(fps=10, workspace=ws, cartesian=cartesian).check(FR3_HOME, a)
    assert reason is not None and reason.startswith(expected), reason
    assert "at frame" in reason


def test_workspace_reads_the_state_and_lets_a_command_lead_into_contact():
    """A command may press up to COMMAND_MARGIN past the box (the arm stops at the surface); the
    real TCP (FK of observation.state) may not leave it at all."""
    from tacodata.stages.filter import COMMAND_MARGIN

    z0 = fk(FR3_HOME)[2, 3]
    ws = Workspace.parse(f"-5,5,-5,5,{z0 - 0.01},5")
    a = np.zeros((T, 7))
    a[:3, 2] = -0.01  # the command goes 2 cm below the box's floor: a press
    chk = KinematicCheck(fps=10, workspace=ws)
    state = np.tile(FR3_HOME, (T, 1))  # the arm stays where it was
    assert chk.check(FR3_HOME, a, state=state)[0] is None
    assert KinematicCheck(fps=10, workspace=ws, command_margin=0.0).check(FR3_HOME, a)[0].code is Code.WORKSPACE
    deep = a.copy()
    deep[:8, 2] = -0.01  # 7 cm below: more than a press
    r = chk.check(FR3_HOME, deep, state=state)[0]
    assert r.code is Code.WORKSPACE and r.startswith("workspace: commanded TCP z") and COMMAND_MARGIN < 0.07
    sunk = state.copy()
    low = np.array(FR3_HOME, dtype=float)
    low[3] -= 0.3  # the elbow bends: the real TCP drops below the box
    assert fk(low)[2, 3] < z0 - 0.01
    sunk[5:] = low
    r = chk.check(FR3_HOME, np.zeros((T, 7)), state=sunk)[0]
    assert r.code is Code.WORKSPACE and r.startswith("workspace: TCP (observation.state) z") and r.frame == 5


def test_joint_position_limit():
    chk = KinematicCheck(fps=10)
    q = np.tile(FR3_HOME, (3, 1))
    q[2, 3] = -0.05  # joint 4 above its maximum of -0.1518
    assert chk.limits(q).startswith("joint position: joint 4 = -0.050 rad at frame 2")


def test_tactile_reasons():
    x = np.zeros((5, 12))
    assert tactile_reason(x, BOUNDS) is None
    x[3, 8] = 25.0
    assert tactile_reason(x, BOUNDS) == "tactile: right.fz = 25.000 at frame 3 outside [-5.000, 20.000]"
    x = np.zeros((5, 12))
    x[2:, 2] = 10.0
    assert tactile_reason(x, BOUNDS) == "tactile change: left.fz changes 10.000 at frame 2 (max 4.000)"


def test_selection_hand_computed():
    groups = np.array(["a"] * 5 + ["b"] * 3)
    valid = np.array([True, True, False, True, True, True, True, False])
    gain = np.array([0.5, 0.2, 0.9, 0.5, -0.1, 0.3, 0.1, 0.8])
    seeds = np.array([7, 1, 2, 3, 4, 5, 6, 7])
    kept = select(groups, valid, gain, seeds, k2=2, tau_p=0.0)
    # group a: valid with g>=0 are 0 (0.5, seed 7), 1 (0.2), 3 (0.5, seed 3) -> top 2: 3 then 0 (tie on seed)
    # group b: 5 (0.3), 6 (0.1) -> both
    assert np.flatnonzero(kept).tolist() == [0, 3, 5, 6]
    kept = select(groups, valid, gain, seeds, k2=8, tau_p=0.25)
    assert np.flatnonzero(kept).tolist() == [0, 3, 5]


def test_bounds_kernel_ignores_episode_boundaries():
    x = np.zeros((6, 12))
    x[3:, 0] = 100.0  # a jump only between episode 0 (3 frames) and episode 1
    b = bounds_kernel(x, np.array([3, 3]), quantile=0.0, margin=0.0, floor=0.01)
    assert b["max_change"][0] == 0.01
    assert b["min"][0] == -0.01 and b["max"][0] == 100.01


def test_calibrate_on_demos(lerobot_ds):
    doc = calibrate(td.open(lerobot_ds), sources=("demo",), failures="exclude", margin=0.0, quantile=0.0, floor=0.0)
    ds = td.open(lerobot_ds)
    demos = [e for e, s in enumerate(ds.episodes_sidecar["source"].to_pylist()) if s == "demo"]
    x = np.concatenate([ds.column("observation.tactile")[ds.episode_slice(e)] for e in demos])
    np.testing.assert_allclose(doc["min"], x.min(axis=0), rtol=1e-6)
    np.testing.assert_allclose(doc["max"], x.max(axis=0), rtol=1e-6)
    assert doc["channels"] == synthetic.TACTILE_NAMES and doc["source"]["episodes"] == len(demos)


def test_calibrate_counts_further_real_datasets(lerobot_ds, tmp_path):
    """``also`` (the loop's policy rollouts, the CLI's further inputs): their episodes count as the
    first dataset's, so a rollout's stronger press widens the bounds."""
    ds = td.open(lerobot_ds)
    tac = ds.column("observation.tactile")
    harder = td.with_columns(ds, {"observation.tactile": tac * 3.0}, tmp_path / "harder", stage="test")
    one = calibrate(ds, quantile=0.0, margin=0.0, floor=0.0)
    both = calibrate(ds, also=(harder,), quantile=0.0, margin=0.0, floor=0.0)
    x = np.concatenate([tac, tac * 3.0])
    np.testing.assert_allclose(both["max"], x.max(axis=0), rtol=1e-6)
    np.testing.assert_allclose(both["min"], x.min(axis=0), rtol=1e-6)
    assert (np.asarray(both["max"]) > np.asarray(one["max"])).any()
    assert both["source"]["episodes"] == 2 * one["source"]["episodes"]
    assert both["source"]["also"] == [str((tmp_path / "harder").resolve())] and "also" not in one["source"]
    assert sum(both["source"]["by_kind"].values()) == 2 * sum(one["source"]["by_kind"].values())
    res = run("calibrate", lerobot_ds, tmp_path / "harder", "--quantile", "0", "--margin", "0", "--floor", "0",
              "-o", tmp_path / "b.json")
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "b.json").read_text())["max"] == both["max"]
    assert_user_error(run("calibrate", lerobot_ds, tmp_path / "none", "-o", tmp_path / "c.json"), "none")
    assert not (tmp_path / "c.json").exists()


def test_residual_margin_and_noise_factor_widen_the_residual_checks(lerobot_ds, tmp_path):
    ds = td.open(lerobot_ds)
    base = calibrate(ds)
    wide = calibrate(ds, residual_margin=8.0, noise_factor=3.0)
    assert wide["params"]["noise_factor"] == 3.0 and wide["params"]["residual_margin"] == 8.0
    np.testing.assert_allclose(np.asarray(wide["max_roughness"]) / np.asarray(base["max_roughness"]), 2.0,
                               rtol=1e-6)  # noise bound = noise_factor x the real data's largest statistic
    assert (np.asarray(wide["max_spike"]) >= np.asarray(base["max_spike"])).all()
    assert wide["min"] == base["min"] and wide["max"] == base["max"]  # the value bounds are margin's
    res = run("calibrate", lerobot_ds, "--noise-factor", "3", "--residual-margin", "8", "-o", tmp_path / "w.json")
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "w.json").read_text())["max_roughness"] == wide["max_roughness"]
    assert_user_error(run("calibrate", lerobot_ds, "--noise-factor", "0", "-o", tmp_path / "z.json"),
                      "--noise-factor")
    assert not (tmp_path / "z.json").exists()


# ---- the stage, through the CLI ------------------------------------------------------------------------
def test_filter_end_to_end(tmp_path):
    rng = np.random.default_rng(0)
    spike = rng.normal(0, 0.3, (T, 12))
    spike[7, 2] = 500.0
    nan = rng.normal(0, 0.3, (T, 12))
    nan[4, 0] = np.nan
    fast = np.zeros((T, 7), np.float32)
    fast[:2, 1] = 0.2
    episodes = [candidate(gentle(rng), progress_end=0.9, seed=0),    # kept (gain 0.6)
                candidate(gentle(rng), progress_end=0.5, seed=1),    # kept (gain 0.2)
                candidate(gentle(rng), progress_end=0.35, seed=2),   # valid, gain 0.05 < τ_p
                candidate(gentle(rng), tactile=spike, seed=3),       # force spike
                candidate(fast, seed=4),                             # 0 → 2 m/s in one frame
                candidate(gentle(rng), progress_end=0.7, seed=5, frame=9)]  # another anchor: kept
    episodes.append(candidate(gentle(rng), tactile=nan, seed=6))    # NaN
    cands = write(tmp_path, episodes)
    bounds = tmp_path / "bounds.json"
    bounds.write_text(json.dumps(BOUNDS))
    res = run("filter", cands.root, "--bounds", bounds, "--tau-p", "0.1", "--k2", "2", "-o", tmp_path / "kept")
    assert res.returncode == 0, res.stderr
    assert "tcp acceleration" in res.stdout and "ranked out" in res.stdout
    kept = td.open(tmp_path / "kept")
    assert kept.num_episodes == 3
    side = kept.episodes_sidecar.to_pylist()
    assert [r["seed"] for r in side] == [0, 1, 5]
    assert [round(r["gain"], 3) for r in side] == [0.6, 0.2, 0.4]
    assert all(r["valid"] and r["reason"] == "" for r in side)
    verdicts = kept.sidecar("verdicts").to_pylist()
    assert len(verdicts) == 7
    by_seed = {v["seed"]: v for v in verdicts}
    assert by_seed[3]["reason"] == "tactile: left.fz = 500.000 at frame 7 outside [-5.000, 20.000]"
    assert by_seed[6]["reason"] == "non-finite: observation.tactile at frame 4"
    assert by_seed[2]["valid"] and not by_seed[2]["kept"] and by_seed[2]["reason"].startswith("ranked out")
    assert by_seed[4]["reason"].startswith("tcp acceleration") and not by_seed[4]["valid"]
    assert kept.lineage["params"]["kept"] == 3 and kept.lineage["stage"] == "filter"


def test_filter_force_spike_and_nothing_kept(tmp_path):
    rng = np.random.default_rng(0)
    spike = rng.normal(0, 0.3, (T, 12))
    spike[7, 2] = 500.0
    cands = write(tmp_path, [candidate(gentle(rng), tactile=spike, seed=3)])
    bounds = tmp_path / "bounds.json"
    bounds.write_text(json.dumps(BOUNDS))
    res = run("filter", cands.root, "--bounds", bounds, "-o", tmp_path / "kept")
    assert_user_error(res, "none of 1 candidates was kept", "tactile 1")
    assert not (tmp_path / "kept").exists()


def test_calibrate_cli_and_bad_inputs(lerobot_ds, tmp_path):
    res = run("calibrate", lerobot_ds, "-o", tmp_path / "b.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "b.json").read_text())
    assert len(doc["min"]) == 12 and all(lo < hi for lo, hi in zip(doc["min"], doc["max"], strict=True))
    assert_user_error(run("calibrate", lerobot_ds, "-o", tmp_path / "b.json"), "already exists")
    assert doc["version"] == 3 and doc["source"]["failures"] == "whole" and "quantiles" in doc
    assert np.shape(doc["cross_channel"]) == (12, 12)
    ds = td.open(lerobot_ds)
    assert doc["source"]["episodes"] == ds.num_episodes  # all real episodes, failed ones included
    assert_user_error(run("calibrate", lerobot_ds, "--sources", "imagined", "-o", tmp_path / "c.json"),
                      "not real data")
    assert_user_error(run("calibrate", lerobot_ds, "--failures", "some", "-o", tmp_path / "c.json"), "--failures")
    assert not (tmp_path / "c.json").exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**BOUNDS, "min": [0.0] * 11}))
    assert_user_error(run("filter", lerobot_ds, "--bounds", bad, "-o", tmp_path / "k"), "min")
    assert_user_error(run("filter", lerobot_ds, "--bounds", tmp_path / "b.json", "-o", tmp_path / "k"),
                      "progress_pred")
    assert_user_error(run("filter", lerobot_ds, "--bounds", tmp_path / "b.json", "--workspace", "1,2,3",
                          "-o", tmp_path / "k"), "--workspace")
    assert not (tmp_path / "k").exists()


# ---- typed reasons, stats, nothing kept -------------------------------------------------------------------
def test_reasons_are_typed_and_render_as_text():
    x = np.zeros((5, 12))
    x[3, 8] = 25.0
    r = tactile_reason(x, BOUNDS)
    assert r.code is Code.TACTILE and r.frame == 3 and r.value == 25.0
    assert r.detail == "right.fz = 25.000 at frame 3 outside [-5.000, 20.000]"
    assert r == "tactile: " + r.detail  # stored in the verdicts as its text
    import pickle

    again = pickle.loads(pickle.dumps(r))  # through a Ray worker
    assert again.code is Code.TACTILE and again.frame == 3 and again == r
    a = np.zeros((T, 7))
    a[:2, 1] = 0.2
    reason, _ = KinematicCheck(fps=10, workspace=Workspace.parse("-5,5,-5,5,-5,5")).check(FR3_HOME, a)
    assert reason.code is Code.TCP_ACCELERATION and reason.frame is not None


def test_anchor_frame_values_are_never_rejected():
    x = np.zeros((4, 12))
    x[:, 2] = 30.0  # above max 20 on every frame, changes 0: the anchor (frame 0) has it, so it passes
    assert tactile_reason(x, BOUNDS) is None
    x[2, 2] = 31.0  # beyond the anchor's own value: rejected
    assert tactile_reason(x, BOUNDS).code is Code.TACTILE


def test_v3_checks_spike_noise_frozen():
    """Version 3: spikes and noise on the residual the other channels do not explain."""
    rng = np.random.default_rng(0)
    smooth = np.cumsum(rng.normal(0, 0.05, (200, 12)), axis=0) + 0.001 * rng.normal(size=(200, 12))
    b = {"channels": synthetic.TACTILE_NAMES, "version": 3,
         **bounds_kernel(smooth, np.array([100, 100]), quantile=0.0, margin=0.5, floor=0.01, spike_share=0.0)}
    assert np.shape(b["cross_channel"]) == (12, 12) and np.all(np.diag(b["cross_channel"]) == 0)
    seg = smooth[20:33].copy()
    assert tactile_reason(seg, b) is None
    spike = seg.copy()
    spike[6, 4] += 0.9 * b["max_change"][4]  # within the change bound, but up and back, on one channel
    r = tactile_reason(spike, b)
    assert r.code is Code.TACTILE_SPIKE and r.frame == 6
    frozen = seg.copy()
    frozen[5:] = frozen[5]
    r = tactile_reason(frozen, b)
    assert r.code is Code.TACTILE_FROZEN and r.frame == 5
    noisy = seg + rng.normal(0, 1, seg.shape) * np.asarray(b["max_roughness"]) * 3
    wide = {**b, "min": [-100.0] * 12, "max": [100.0] * 12, "max_change": [100.0] * 12, "max_spike": [100.0] * 12}
    assert tactile_reason(noisy, wide).code is Code.TACTILE_NOISE  # in range, small steps, but rough
    assert b["max_repeat"] == [0] * 12 and b["roughness_window"] == 9


def test_cross_channel_model_explains_a_pad_moving_together():
    """A transient on a pad's force and its torque together (a contact) is explained; the same
    excursion on the force alone (a sensor spike) is not."""
    from tacodata.stages.calibrate import cross_channel_weights, median_residual, unexplained

    rng = np.random.default_rng(1)
    x = 0.01 * rng.normal(size=(400, 12))
    events = rng.choice(np.arange(2, 398), 40, replace=False)
    amp = rng.uniform(-5, 5, 40)
    x[events, 2] += amp          # left.fz
    x[events, 3] += 0.1 * amp    # left.tx moves with it
    w = cross_channel_weights(median_residual(x))
    assert abs(w[3, 2] - 10) < 1.0  # fz's residual is predicted from tx's
    seg = 0.01 * rng.normal(size=(13, 12))
    contact, fault = seg.copy(), seg.copy()
    contact[6, 2] += 4.0
    contact[6, 3] += 0.4
    fault[6, 2] += 4.0
    assert np.abs(unexplained(contact, w)[5, 2]) < 0.5 < 3.5 < np.abs(unexplained(fault, w)[5, 2])


def test_v2_bounds_keep_their_meaning():
    """A version-2 document (no cross_channel) checks one-frame excursions and second differences."""
    b = {"channels": synthetic.TACTILE_NAMES, "version": 2, "min": [-100.0] * 12, "max": [100.0] * 12,
         "max_change": [100.0] * 12, "max_spike": [1.0] * 12, "max_roughness": [0.5] * 12, "roughness_window": 9,
         "max_repeat": [20] * 12}
    x = np.linspace(0, 1, 13)[:, None] * np.ones((1, 12))
    assert tactile_reason(x, b) is None
    y = x.copy()
    y[6, 4] += 2.0
    assert tactile_reason(y, b).code is Code.TACTILE_SPIKE
    z = x + np.where(np.arange(13) % 2, 0.4, -0.4)[:, None]  # zig-zag: up-and-back on every frame
    assert tactile_reason(z, {**b, "max_spike": [100.0] * 12}).code is Code.TACTILE_NOISE


def test_version_3_bounds_without_the_model_are_refused(tmp_path):
    from tacodata.errors import TacoError
    from tacodata.stages.calibrate import load_bounds

    doc = {"version": 3, "channels": synthetic.TACTILE_NAMES, "min": [-1.0] * 12, "max": [1.0] * 12,
           "max_change": [1.0] * 12, "max_spike": [1.0] * 12}
    path = tmp_path / "b.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(TacoError, match="cross_channel"):
        load_bounds(path)
    path.write_text(json.dumps({**doc, "version": 2}))
    assert load_bounds(path)["version"] == 2


def test_filter_stats_and_nothing_kept(tmp_path):
    rng = np.random.default_rng(0)
    spike = rng.normal(0, 0.3, (T, 12))
    spike[7, 2] = 500.0
    fast = np.zeros((T, 7), np.float32)
    fast[:2, 1] = 0.2
    cands = write(tmp_path, [candidate(gentle(rng), seed=0), candidate(gentle(rng), tactile=spike, seed=1),
                             candidate(fast, seed=2), candidate(gentle(rng), progress_end=0.1, seed=3)])
    res, stats = filter_candidates(cands, out=tmp_path / "kept", bounds=BOUNDS)
    assert isinstance(stats, FilterStats)
    assert (stats.candidates, stats.valid, stats.kept) == (4, 2, 1)
    assert stats.rejected == {Code.TACTILE: 1, Code.TCP_ACCELERATION: 1, Code.RANKED_OUT: 1}
    assert stats.shares()["kept"] == 0.25 and stats.as_dict()["tactile"] == 1
    assert res.lineage["params"]["rejected"] == {"tactile": 1, "tcp acceleration": 1, "ranked out": 1}
    bad = write(tmp_path, [candidate(gentle(rng), tactile=spike, seed=1)], name="bad")
    with pytest.raises(NothingKept) as err:
        filter_candidates(bad, out=tmp_path / "none", bounds=BOUNDS)
    assert err.value.reasons == {"tactile": 1}
    assert not (tmp_path / "none").exists()


# ---- observation.state for candidates without one (vtdit) -----------------------------------------------
def test_gripper_opening_follows_the_command():
    # anchor holds an object at 24 mm, closed; keeps it, then opens fully
    np.testing.assert_allclose(gripper_opening(0.024, np.array([1, 1, 1, 0, 0])), [0.024, 0.024, 0.024, 0.024, 0.08])
    # anchor open at 80 mm; closes on nothing known
    np.testing.assert_allclose(gripper_opening(0.08, np.array([0, 1, 1])), [0.08, 0.08, 0.0])


def test_filter_derives_state_for_candidates_without_one(tmp_path):
    rng = np.random.default_rng(3)
    eps = []
    for seed in range(3):
        ep = candidate(gentle(rng), seed=seed, frame=seed)
        a = ep.columns["action"]
        a[:, 6] = [1.0] * 6 + [0.0] * (T - 6)  # closed, then opens at action 6
        ep.columns.pop("observation.state")
        ep.sidecar["anchor_state"] = [*FR3_HOME.tolist(), 0.03]
        eps.append(ep)
    feats = {k: v for k, v in {**synthetic.features(SIZE), "progress_pred": {"dtype": "float32", "shape": [1],
                                                                              "names": None}}.items()
             if k != "observation.state"}
    cands = td.append_episodes(None, eps, tmp_path / "cands", stage="imagine", fps=10, features=feats,
                               robot_type="fr3", sidecars={"robot.json": synthetic.ROBOT_JSON})
    assert "observation.state" not in cands.features
    res = run("filter", cands.root, "--bounds", _bounds_file(tmp_path), "-o", tmp_path / "kept")
    assert res.returncode == 0, res.stderr
    kept = td.open(tmp_path / "kept")
    feat = kept.features["observation.state"]
    assert feat["shape"] == [8] and feat["dtype"] == "float32"
    state, actions = kept.column("observation.state"), kept.column("action")
    for e in range(kept.num_episodes):
        sl = kept.episode_slice(e)
        poses = commanded_poses(fk(FR3_HOME), actions[sl].astype(np.float64))
        for s in range(T):
            assert np.linalg.norm(fk(state[sl][s, :7].astype(np.float64))[:3, 3] - poses[s, :3, 3]) < 1.5e-3
        np.testing.assert_allclose(state[sl][:, 7], [0.03] * 7 + [0.08] * (T - 7), atol=1e-6)
    assert "observation.state" in kept.lineage["params"]["derived"]
    assert td.lineage_parent(kept).resolve() == cands.root.resolve()


def _bounds_file(tmp_path):
    path = tmp_path / "bounds.json"
    path.write_text(json.dumps(BOUNDS))
    return path


def test_bad_margins_are_refused_and_nothing_is_written(tmp_path, lerobot_ds):
    from tacodata.errors import BadParameter

    rng = np.random.default_rng(0)
    cands = write(tmp_path, [candidate(gentle(rng), seed=0)])
    with pytest.raises(BadParameter, match="command-margin"):
        filter_candidates(cands, out=tmp_path / "kept", bounds=BOUNDS, command_margin=-0.01)
    assert not (tmp_path / "kept").exists()
    with pytest.raises(BadParameter, match="spike.share"):
        calibrate(td.open(lerobot_ds), spike_share=1.5)

"""The validity checks on MuJoCo-made ground truth and on the corruptions of benchmarks/bench_validity.py:
real physics passes every check; each corruption is caught, for its own reason."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from tacodata.stages.calibrate import calibrate
from tacodata.stages.filter import Code, KinematicCheck, Workspace, tactile_reason

_spec = importlib.util.spec_from_file_location(
    "bench_validity", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_validity.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def insert(tmp_path_factory):
    """Bounds calibrated on one simulator seed; sim-generator segments anchored in another's failures."""
    from tacodata.sim import generate
    from tacodata.sim.record import ROBOT_JSON

    root = tmp_path_factory.mktemp("validity")
    cal = generate("insert", root / "cal", demos=4, rollouts=16, seed=21, size=32, progress=False)
    # seed 27: two of its four rollouts fail (the anchors are in failures)
    ev = generate("insert", root / "eval", demos=0, rollouts=4, seed=27, size=32, progress=False)
    segs = bench.sim_segments(ev, horizon=8, per_anchor=2, seed=0)
    x = cal.column("observation.tactile").astype(np.float64)
    scale = np.quantile(x, 0.999, axis=0) - np.quantile(x, 0.001, axis=0)
    ws = ROBOT_JSON["workspace"]
    checks = bench.Checks("insert", calibrate(cal), (ws["min"], ws["max"]))
    from tacodata.stages.replay import tactile_scale

    checks.scale = tactile_scale(ev)
    yield segs, checks, scale
    checks.close()


def test_mujoco_made_segments_pass_every_check(insert):
    segs, checks, _ = insert
    assert len(segs) >= 8
    verdicts = [(checks.tactile(s), checks.kinematic(s), checks.replay(s)) for s in segs]
    clean = [v for v in verdicts if v == (None, None, None)]
    # measured on this fixture; benchmarks/RESULTS-validity.md has the large-sample rates
    assert len(clean) >= 0.8 * len(segs), [v for v in verdicts if v != (None, None, None)]
    assert sum(v[2] is None for v in verdicts) >= 0.9 * len(segs)


def _first_caught(segs, make, check):
    """(reasons of every caught copy, number of copies)."""
    found = [check(make(s)) for s in segs]
    return [r for r in found if r is not None], len(found)


TACTILE_EXPECTED = {
    "frozen": {Code.TACTILE_FROZEN},
    "sign flip": {Code.TACTILE},                                         # a pad's normal force pulls
    "noise": {Code.TACTILE_NOISE, Code.TACTILE_SPIKE, Code.TACTILE, Code.TACTILE_CHANGE},
    "swapped fingers": {Code.TACTILE, Code.TACTILE_CHANGE, Code.TACTILE_SPIKE, Code.TACTILE_NOISE},
}


@pytest.mark.parametrize("kind", list(TACTILE_EXPECTED))
def test_tactile_corruptions_are_caught_for_their_reason(insert, kind):
    segs, checks, scale = insert
    segs = [s for s in segs if checks.tactile(s) is None]  # copies of segments the checks pass
    rng = np.random.default_rng(1)
    if kind == "noise":  # σ = 30% of each channel's range here; the benchmark's 10% is caught less often
        scale = 3 * scale
    caught, n = _first_caught(segs, lambda s: {**s, "tactile": bench.corrupt_tactile(s["tactile"], kind, rng, scale)},
                              checks.tactile)
    assert caught, f"no {kind} copy was caught"
    assert {r.code for r in caught} <= TACTILE_EXPECTED[kind]
    if kind in ("frozen", "sign flip"):
        assert len(caught) == n  # every copy


@pytest.mark.parametrize("kind", ["spike", "swapped fingers", "time reversal"])
def test_the_replayed_physics_catches_what_the_tactile_bounds_miss(insert, kind):
    """The corruptions made of real values (docs/filter.md: the bounds catch 3-40 % of them) differ
    from the wrench the simulator's controller produces for the segment's commands; the
    MuJoCo-made segments themselves agree with it."""
    segs, checks, scale = insert
    assert all(checks.physics(s) is None for s in segs)
    rng = np.random.default_rng(3)
    copies = [{**s, "tactile": bench.corrupt_tactile(s["tactile"], kind, rng, scale)} for s in segs]
    found = [checks.physics(c) for c in copies]
    assert all(r is not None and r.startswith("tactile mismatch") for r in found), found


def test_time_reversal_is_caught_at_the_anchor_seam_only(insert):
    """Per-frame and local checks are blind to the direction of time; a reversed segment shows
    only where it meets the real anchor frame (docs/filter.md: detection is low)."""
    segs, checks, _ = insert
    b = checks.bounds
    s = next(s for s in segs if checks.tactile(s) is None)
    x = np.array(s["tactile"], dtype=np.float64)
    c = 8  # right.fz
    rise = min(2.5 * b["max_change"][c], 0.9 * (b["max"][c] - x[0, c]))
    ramp = x.copy()
    ramp[1:, c] = x[0, c] + np.linspace(1 / (len(x) - 1), 1, len(x) - 1) * rise
    assert rise > b["max_change"][c] and tactile_reason(ramp, b) is None  # a rise the checks accept …
    rev = ramp.copy()
    rev[1:] = ramp[1:][::-1]
    r = tactile_reason(rev, b)  # … reversed, it jumps at frame 1
    assert r.code is Code.TACTILE_CHANGE and r.frame == 1


def test_a_spike_is_caught_as_a_spike(insert):
    segs, checks, _ = insert
    s = next(s for s in segs if checks.tactile(s) is None)
    b = checks.bounds
    x = np.array(s["tactile"], dtype=np.float64)
    c = int(np.argmax(np.asarray(b["max_change"]) - np.asarray(b["max_spike"])))
    amp = (b["max_change"][c] + b["max_spike"][c]) / 2  # above the spike bound, within the change bound
    f = 4
    sign = 1.0 if x[f, c] + amp <= b["max"][c] else -1.0
    x[f, c] += sign * amp
    r = tactile_reason(x, b)
    assert r.code is Code.TACTILE_SPIKE and r.frame == f


KINEMATIC_EXPECTED = {
    "teleport": {Code.TCP_ACCELERATION},                 # 0.15 m in one frame: 15 m/s² > 9
    "joint-limit excursion": {Code.TCP_VELOCITY},        # 0.35 rad per frame: 3.5 rad/s > 2.5
    "into the table": {Code.WORKSPACE},
    "3x speed": {Code.WORKSPACE, Code.UNREACHABLE, Code.TCP_VELOCITY, Code.TCP_ACCELERATION, Code.JOINT_VELOCITY,
                 Code.JOINT_ACCELERATION},
    "unreachable pose": {Code.WORKSPACE},
}


@pytest.mark.parametrize("kind", list(KINEMATIC_EXPECTED))
def test_kinematic_corruptions_are_caught_for_their_reason(insert, kind):
    segs, checks, _ = insert
    segs = [s for s in segs if checks.kinematic(s) is None]
    rng = np.random.default_rng(2)
    caught, n = _first_caught(segs, lambda s: {**s, "action": bench.corrupt_actions(s["action"], kind, rng)},
                              checks.kinematic)
    assert caught and {r.code for r in caught} <= KINEMATIC_EXPECTED[kind]
    if kind in ("teleport", "joint-limit excursion", "into the table", "unreachable pose"):
        assert len(caught) == n


def test_out_of_reach_inside_the_box_is_unreachable(insert):
    segs, _, _ = insert
    s = segs[0]
    a = np.array(s["action"], dtype=np.float64)
    # the IK's verdict (the jump is also faster than the FR3's 3 m/s: the Cartesian check, off here, says so first)
    chk = KinematicCheck(fps=10, workspace=Workspace.parse(None), cartesian=False)
    a[0, :3] = np.array([0.7, 0.7, 0.5]) - chk.tcp(s["q0"][:7])[:3, 3]  # inside the reach box, 1 m from the shoulder
    reason, _ = chk.check(s["q0"][:7], a)
    assert reason.code is Code.UNREACHABLE


def test_table_corruption_fails_replay(insert):
    segs, checks, _ = insert
    s = next(s for s in segs if checks.replay(s) is None)
    a = np.array(s["action"], dtype=np.float64)
    a[:-1, 2] -= 0.02
    assert checks.replay({**s, "action": a}) is not None


def test_a_slow_wrist_rotation_past_the_limit_is_a_joint_position_fault(insert):
    """Below the FR3's 2.5 rad/s Cartesian limit, a rotation about the approach axis that goes on
    past joint 7's range is caught by the joint limits (the corruption of the benchmark, at
    3.5 rad/s, is caught by the Cartesian limit first)."""
    segs, _, _ = insert
    s = segs[0]
    chk = KinematicCheck(fps=10, workspace=Workspace.parse(None))
    q7 = float(s["q0"][6])
    sign = 1.0 if 3.0159 - q7 < q7 + 3.0159 else -1.0  # towards the nearer end of joint 7's range
    a = np.zeros((40, 7))
    a[:-1, 5] = sign * 0.2  # 2 rad/s about base z (the downward TCP's approach axis), 7.8 rad in all
    reason, _ = chk.check(s["q0"][:7], a)
    assert reason is not None and reason.code in {Code.JOINT_POSITION, Code.UNREACHABLE}, reason
    assert KinematicCheck(fps=10, workspace=Workspace.parse(None)).check(s["q0"][:7], a[:3])[0] is None

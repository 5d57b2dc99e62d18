"""tacodata.robot: one FR3 description, checked against itself (MuJoCo vs Pinocchio), against
Franka's published limits, and for IK round trips."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MUJOCO_GL", "egl")

from tacodata import robot  # noqa: E402

# Franka's published FR3 limits ("Limits for Franka Research 3", docs/control_parameters), typed in
# from the documentation, not from tacodata.
PUBLISHED = {
    "q_max": [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159],
    "q_min": [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159],
    "dq_max": [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26],
    "ddq_max": [10.0] * 7,
    "dddq_max": [5000.0] * 7,
    "tau_max": [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0],
}

def _configs(margin: float):
    return st.lists(st.floats(margin, 1.0 - margin, allow_nan=False), min_size=7, max_size=7).map(
        lambda u: robot.Q_MIN + np.array(u) * (robot.Q_MAX - robot.Q_MIN))


configs = _configs(0.0)


@pytest.fixture(scope="module")
def mj():
    import mujoco

    from tacodata.sim.scene import scene_xml

    model = mujoco.MjModel.from_xml_string(scene_xml("insert", 32))
    return model, mujoco.MjData(model)


def _mj_pose(mj, q, site):
    import mujoco

    model, data = mj
    adr = [model.joint(n).qposadr[0] for n in robot.JOINT_NAMES]
    data.qpos[adr] = q
    mujoco.mj_kinematics(model, data)
    s = model.site(site).id
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = data.site_xmat[s].reshape(3, 3), data.site_xpos[s]
    return pose


@settings(max_examples=60, deadline=None)
@given(q=configs)
def test_mujoco_and_pinocchio_agree_on_flange_and_tcp(mj, q):
    for frame in ("flange", "tcp"):
        want, got = _mj_pose(mj, q, frame), robot.fk(q, frame)
        assert np.abs(got[:3, 3] - want[:3, 3]).max() < 1e-6, frame
        assert np.abs(got[:3, :3] - want[:3, :3]).max() < 1e-6, frame


def test_ready_pose_puts_the_hand_where_franka_reports_it():
    # Franka's "ready" pose gives the end-effector (hand TCP) at about (0.307, 0, 0.487) m,
    # pointing straight down.
    pose = robot.fk(robot.FR3_HOME, "tcp")
    assert pose[2, 2] == pytest.approx(-1.0, abs=1e-3)
    assert np.allclose(pose[:3, 3], [0.307, 0.0, 0.487], atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(q=_configs(0.08), seed=st.integers(0, 2**31 - 1))
def test_ik_round_trips_reachable_poses(q, seed):
    target = robot.fk(q)
    start = np.clip(q + np.random.default_rng(seed).normal(0, 0.15, 7), robot.Q_MIN, robot.Q_MAX)
    sol, ok = robot.ik(target, start, iters=200)
    assert ok
    assert np.all(sol >= robot.Q_MIN) and np.all(sol <= robot.Q_MAX)
    got = robot.fk(sol)
    assert np.abs(got[:3, 3] - target[:3, 3]).max() < 2e-5
    assert np.abs(got[:3, :3] - target[:3, :3]).max() < 2e-4


def test_ik_reports_an_unreachable_pose():
    target = np.eye(4)
    target[:3, 3] = (2.0, 0.0, 0.5)          # far beyond the 0.855 m reach
    _, ok = robot.ik(target)
    assert not ok


def test_jacobian_matches_finite_differences():
    q = robot.FR3_HOME + 0.1
    jac = robot.jacobian(q)
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        fd = (robot.fk(q + dq)[:3, 3] - robot.fk(q - dq)[:3, 3]) / (2 * eps)
        assert np.allclose(jac[:3, j], fd, atol=1e-6)


def test_limits_equal_the_published_numbers(mj):
    lim = robot.limits()
    for key, want in PUBLISHED.items():
        assert lim[key] == pytest.approx(want, abs=0), key
    assert lim["cartesian"]["translation_velocity"] == 3.0 and lim["cartesian"]["rotation_velocity"] == 2.5
    assert lim["finger_max"] == 0.04
    model = robot.pinocchio_model()
    assert np.array_equal(model.lowerPositionLimit, PUBLISHED["q_min"])
    assert np.array_equal(model.upperPositionLimit, PUBLISHED["q_max"])
    assert np.array_equal(model.velocityLimit, PUBLISHED["dq_max"])
    assert np.array_equal(model.effortLimit, PUBLISHED["tau_max"])
    mjm = mj[0]
    ranges = np.array([mjm.joint(n).range for n in robot.JOINT_NAMES])
    assert np.allclose(ranges[:, 0], PUBLISHED["q_min"]) and np.allclose(ranges[:, 1], PUBLISHED["q_max"])
    finger = mjm.joint("left_finger").range
    assert finger[0] == 0 and finger[1] == pytest.approx(0.04)

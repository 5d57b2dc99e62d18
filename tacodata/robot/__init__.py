"""The Franka Research 3: one kinematic description for MuJoCo and Pinocchio, IK and limits.

Everything comes from Franka's published DH table and limits (DESIGN.md, "FR3 facts"); no robot
file is downloaded. :func:`mjcf_arm` emits the MuJoCo bodies (primitive geometry,
position-controlled joints, a parallel gripper whose two fingertip pads carry 6-axis
force–torque sensors) and :func:`pinocchio_model` builds the same chain in Pinocchio, so the
simulator and the kinematic checks of later stages agree by construction (and a test checks it).

    q = FR3_HOME
    pose = fk(q)                       # 4x4 TCP pose in the base frame
    q2, ok = ik(pose, q0=q)            # damped least squares
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

# Craig (modified) DH of the FR3: joint i sits at Rx(alpha_i) Tx(a_i) Tz(d_i) Rz(q_i) of joint i-1.
DH_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
DH_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
DH_ALPHA = (0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2)
FLANGE_D = 0.107
# Franka hand: mounted at -45 deg about the flange z axis; TCP between the fingertips.
HAND_YAW = -np.pi / 4
TCP_D = 0.1034
FINGER_MAX = 0.04

# Published FR3 limits (Franka docs, "Limits for Franka Research 3").
Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
DQ_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
DDQ_MAX = np.full(7, 10.0)
DDDQ_MAX = np.full(7, 5000.0)
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
CARTESIAN_LIMITS = {"translation_velocity": 3.0, "rotation_velocity": 2.5, "translation_acceleration": 9.0,
                    "rotation_acceleration": 17.0, "elbow_velocity": 2.62, "elbow_acceleration": 10.0}
FR3_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
JOINT_NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))

# Simulation gains (not published; chosen for stiff, well-damped position control).
KP = (1500.0, 1500.0, 1200.0, 1200.0, 600.0, 600.0, 400.0)
LINK_MASS = (3.0, 3.0, 2.5, 2.5, 2.0, 1.5, 0.6)


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def joint_placement(i: int) -> tuple[np.ndarray, np.ndarray]:
    """(R, p) of joint i's frame in joint i-1's frame at q_i = 0 (Craig DH)."""
    r = rot_x(DH_ALPHA[i])
    return r, np.array([DH_A[i], 0.0, 0.0]) + r @ np.array([0.0, 0.0, DH_D[i]])


def _quat(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r).reshape(-1))
    return q


def _f(v) -> str:
    return " ".join(f"{x:.10g}" for x in np.atleast_1d(v))


def mjcf_arm(prefix: str = "") -> tuple[str, str, str]:
    """(bodies, actuators, sensors) MJCF fragments of the FR3 with its gripper.

    The arm is visual-only (no collisions with itself or the table); the hand, fingers and pads
    collide. Each fingertip pad is a jointless child body of its finger with a site
    ``{left,right}_ft`` whose frame is x = approach (towards the fingertip), z = pad normal
    (towards the grasped object); the ``force``/``torque`` sensors there give the 12-D tactile.
    """
    colors = ("0.92 0.92 0.94 1", "0.25 0.25 0.28 1")
    body, close = [], []
    for i in range(7):
        r, p = joint_placement(i)
        nxt = joint_placement(i + 1)[1] if i < 6 else np.array([0, 0, FLANGE_D])
        ln = max(float(np.linalg.norm(nxt)), 0.05)
        com = nxt / 2
        rgba = colors[i % 2]
        body.append(
            f'<body name="{prefix}fr3_link{i + 1}" pos="{_f(p)}" quat="{_f(_quat(r))}" gravcomp="1">'
            f'<inertial pos="{_f(com)}" mass="{LINK_MASS[i]}" diaginertia="{_f([0.02 * ln] * 3)}"/>'
            f'<joint name="{prefix}{JOINT_NAMES[i]}" axis="0 0 1" range="{Q_MIN[i]} {Q_MAX[i]}" '
            f'damping="2" armature="0.1"/>'
            f'<geom type="cylinder" size="0.055 0.06" rgba="{rgba}" contype="0" conaffinity="0" group="1"/>'
            + (f'<geom type="capsule" fromto="0 0 0 {_f(nxt)}" size="0.045" rgba="{rgba}" contype="0" '
               f'conaffinity="0" group="1"/>' if np.linalg.norm(nxt) > 1e-6 else ""))
        close.append("</body>")
    hand = f"""
<site name="{prefix}flange" pos="0 0 {FLANGE_D}"/>
<body name="{prefix}hand" pos="0 0 {FLANGE_D}" quat="{_f(_quat(rot_z(HAND_YAW)))}" gravcomp="1">
  <inertial pos="0 0 0.03" mass="0.6" diaginertia="0.002 0.002 0.002"/>
  <geom type="box" size="0.025 0.095 0.028" pos="0 0 0.03" rgba="0.95 0.95 0.95 1" group="1"/>
  <site name="{prefix}tcp" pos="0 0 {TCP_D}" size="0.004" rgba="1 0 0 0"/>
  {_finger(prefix, "left", +1)}
  {_finger(prefix, "right", -1)}
</body>"""
    bodies = "".join(body) + hand + "".join(close)
    acts = "".join(
        f'<position name="{prefix}act{i + 1}" joint="{prefix}{JOINT_NAMES[i]}" kp="{KP[i]}" dampratio="1" '
        f'ctrlrange="{Q_MIN[i]} {Q_MAX[i]}" forcerange="{-TAU_MAX[i]} {TAU_MAX[i]}"/>' for i in range(7))
    acts += "".join(
        f'<position name="{prefix}{s}_finger_act" joint="{prefix}{s}_finger" kp="1500" dampratio="1" '
        f'ctrlrange="0 {FINGER_MAX}" forcerange="-35 35"/>' for s in ("left", "right"))
    sensors = "".join(f'<force name="{prefix}{s}_f" site="{prefix}{s}_ft"/><torque name="{prefix}{s}_t" '
                      f'site="{prefix}{s}_ft"/>' for s in ("left", "right"))
    return bodies, acts, sensors


def _finger(prefix: str, side: str, sign: int) -> str:
    # Finger slides along +y (left) / -y (right) of the hand; its inner face is at |y| = q.
    xy = "0 0 1 -1 0 0" if sign > 0 else "0 0 1 1 0 0"
    pad_z = TCP_D - 0.062
    return f"""
  <body name="{prefix}{side}_finger" pos="0 0 0.062" gravcomp="1">
    <inertial pos="0 {sign * 0.01} 0.02" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
    <joint name="{prefix}{side}_finger" type="slide" axis="0 {sign} 0" range="0 {FINGER_MAX}" damping="5"
           armature="0.05"/>
    <geom type="box" size="0.011 0.006 0.022" pos="0 {sign * 0.012} 0.02" rgba="0.2 0.2 0.22 1" group="1"/>
    <body name="{prefix}{side}_pad" pos="0 0 {pad_z}" gravcomp="1">
      <inertial pos="0 {sign * 0.003} 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>
      <geom name="{prefix}{side}_pad" type="box" size="0.011 0.003 0.012" pos="0 {sign * 0.003} 0"
            rgba="0.85 0.45 0.1 1" friction="1.5 0.02 0.002" condim="6" solref="0.004 1" group="1"/>
      <site name="{prefix}{side}_ft" pos="0 0 0" xyaxes="{xy}" size="0.003"/>
    </body>
  </body>"""


@lru_cache(maxsize=1)
def pinocchio_model():
    """The FR3 arm in Pinocchio with frames ``flange`` and ``tcp`` (the gripper's centre point)
    and the published position, velocity and effort limits."""
    import pinocchio as pin

    model = pin.Model()
    model.name = "fr3"
    parent = 0
    for i in range(7):
        r, p = joint_placement(i)
        jid = model.addJoint(parent, pin.JointModelRZ(), pin.SE3(r, p), JOINT_NAMES[i],
                             TAU_MAX[i:i + 1], DQ_MAX[i:i + 1], Q_MIN[i:i + 1], Q_MAX[i:i + 1])
        model.appendBodyToJoint(jid, pin.Inertia.FromCylinder(LINK_MASS[i], 0.05, 0.2), pin.SE3.Identity())
        model.addFrame(pin.Frame(f"fr3_link{i + 1}", jid, pin.SE3.Identity(), pin.FrameType.BODY))
        parent = jid
    model.addFrame(pin.Frame("flange", parent, pin.SE3(np.eye(3), np.array([0, 0, FLANGE_D])),
                             pin.FrameType.OP_FRAME))
    model.addFrame(pin.Frame("tcp", parent, pin.SE3(rot_z(HAND_YAW), np.array([0, 0, FLANGE_D + TCP_D])),
                             pin.FrameType.OP_FRAME))
    return model


@lru_cache(maxsize=1)
def _data():
    return pinocchio_model().createData()


def fk(q: np.ndarray, frame: str = "tcp") -> np.ndarray:
    """4x4 pose of ``frame`` (``tcp``, ``flange`` or ``fr3_linkN``) in the base frame."""
    import pinocchio as pin

    model, data = pinocchio_model(), _data()
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float)[:7])
    return data.oMf[model.getFrameId(frame)].homogeneous.copy()


def jacobian(q: np.ndarray, frame: str = "tcp", reference: str = "world_aligned") -> np.ndarray:
    """6x7 frame Jacobian [linear; angular]; ``reference`` is ``world_aligned``, ``local`` or ``world``."""
    import pinocchio as pin

    ref = {"world_aligned": pin.LOCAL_WORLD_ALIGNED, "local": pin.LOCAL, "world": pin.WORLD}[reference]
    model, data = pinocchio_model(), _data()
    q = np.asarray(q, dtype=float)[:7]
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    return pin.getFrameJacobian(model, data, model.getFrameId(frame), ref).copy()


def ik(target: np.ndarray, q0: np.ndarray | None = None, *, frame: str = "tcp", iters: int = 100,
       damping: float = 1e-6, tol_pos: float = 1e-5, tol_rot: float = 1e-4,
       step: float = 1.0) -> tuple[np.ndarray, bool]:
    """Damped-least-squares IK for a 4x4 ``target`` pose, from ``q0`` (home by default).

    The damping grows with the squared error (Levenberg-Marquardt style, ``damping`` + |e|^2/2):
    robust far from the target and near singularities, fast convergence close to it.
    Returns (q, converged); q stays inside the published position limits throughout.
    """
    import pinocchio as pin

    model, data = pinocchio_model(), _data()
    fid = model.getFrameId(frame)
    want = pin.SE3(np.asarray(target, dtype=float))
    q = np.clip(np.array(FR3_HOME if q0 is None else q0, dtype=float)[:7], Q_MIN, Q_MAX)
    eye = np.eye(6)
    for _ in range(iters):
        pin.framesForwardKinematics(model, data, q)
        cur = data.oMf[fid]
        err = pin.log6(cur.actInv(want)).vector      # in the local frame
        if np.linalg.norm(err[:3]) < tol_pos and np.linalg.norm(err[3:]) < tol_rot:
            return q, True
        jac = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
        jac = pin.Jlog6(cur.actInv(want).inverse()) @ jac
        lam = damping + 0.5 * float(err @ err)
        dq = jac.T @ np.linalg.solve(jac @ jac.T + lam * eye, err)
        q = np.clip(q + step * dq, Q_MIN, Q_MAX)
    pin.framesForwardKinematics(model, data, q)
    err = pin.log6(data.oMf[fid].actInv(want)).vector
    return q, bool(np.linalg.norm(err[:3]) < tol_pos and np.linalg.norm(err[3:]) < tol_rot)


def limits() -> dict:
    """The published FR3 limit tables (rad, rad/s, rad/s², rad/s³, N·m; Cartesian in m and rad)."""
    return {"q_min": Q_MIN.tolist(), "q_max": Q_MAX.tolist(), "dq_max": DQ_MAX.tolist(),
            "ddq_max": DDQ_MAX.tolist(), "dddq_max": DDDQ_MAX.tolist(), "tau_max": TAU_MAX.tolist(),
            "cartesian": dict(CARTESIAN_LIMITS), "finger_max": FINGER_MAX}

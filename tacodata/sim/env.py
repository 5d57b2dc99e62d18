"""The simulated FR3 environment: delta end-effector control and the scripted expert, for any
task of :mod:`tacodata.sim.tasks` (which holds everything task-specific).

Everything the next frame depends on lives in MuJoCo's integration state
(``mjSTATE_INTEGRATION``: time, qpos, qvel, actuator state, controls, warm start and
``userdata``). ``userdata`` holds the frame counter, the commanded end-effector pose, the gripper
command, the task's plan parameters (object positions, schedule) and its memory (how much of
the whiteboard mark is left), so restoring one stored vector restores the frame exactly and the
expert can continue from there (:func:`restore`).
"""

from __future__ import annotations

import os

import numpy as np

from tacodata.dataset.layout import read_json
from tacodata.errors import TacoError

os.environ.setdefault("MUJOCO_GL", "egl")

FPS = 10
SUBSTEPS = 50                    # 2 ms physics steps per 100 ms frame
MAX_STEP = 0.06                  # m per frame the expert commands at most (0.6 m/s)
WORKSPACE = (np.array([0.2, -0.45, 0.0]), np.array([0.8, 0.45, 0.5]))   # box for the commanded TCP
R_DOWN = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])   # TCP z down, fingers closing along world x
START_POS = np.array([0.42, -0.02, 0.25])

# userdata layout
U_T, U_POS, U_QUAT, U_GRIP, U_PARAMS, U_MEM = 0, slice(1, 4), slice(4, 8), 8, slice(10, 30), slice(30, 50)
# The expert's schedule, plan-parameter slot P_SCHEDULE: 0 = piecewise-linear between waypoints
# (every dataset written before 2026-12-15 13:00 UTC; restored states keep it), 1 = that path
# averaged over a sliding window (:func:`schedule_target`), so no waypoint corner is a velocity
# step and the FR3's joint acceleration stays below its 10 rad/s^2 limit (the linear corners
# reached 10.2-13.6 rad/s^2 at 10 fps).
P_SCHEDULE = 19
SCHEDULES = {"linear": 0, "smooth": 1}
SMOOTH_WIDTH = 3.0

from tacodata.sim.tasks import TASKS, get  # noqa: E402, F401  (TASKS: older imports)
from tacodata.sim.tasks.wipe_whiteboard import WIPE_DEPTH, WIPE_THRESHOLD  # noqa: E402, F401


def euler_to_mat(e: np.ndarray) -> np.ndarray:
    """Extrinsic x-y-z Euler angles (rad) to a rotation matrix: R = Rz(e2) Ry(e1) Rx(e0)."""
    from tacodata.robot import rot_x, rot_z

    cb, sb = np.cos(e[1]), np.sin(e[1])
    ry = np.array([[cb, 0, sb], [0, 1.0, 0], [-sb, 0, cb]])
    return rot_z(e[2]) @ ry @ rot_x(e[0])


def mat_to_euler(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_mat` (pitch in [-pi/2, pi/2])."""
    pitch = -np.arcsin(np.clip(r[2, 0], -1.0, 1.0))
    return np.array([np.arctan2(r[2, 1], r[2, 2]), pitch, np.arctan2(r[1, 0], r[0, 0])])


def _quat_to_mat(q):
    import mujoco

    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def _mat_to_quat(r):
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, float).reshape(-1))
    return q


def plan(task: str, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The expert's waypoints (frames, TCP positions, gripper commands) from the plan parameters:
    the task's schedule (45 frames unless :attr:`SimTask.schedule_end` says otherwise) stretched
    to the episode length ``params[0]``."""
    length = int(params[0])
    spec = get(task)
    pts = np.array(spec.waypoints(params), dtype=float)
    frames = np.round(pts[:, 0] * (length - 1) / spec.schedule_end)
    frames = np.maximum.accumulate(frames + np.arange(len(frames)) * 1e-3)   # keep them increasing
    return frames, pts[:, 1:4], pts[:, 4]


def schedule_target(frames: np.ndarray, pts: np.ndarray, t: float, smooth: bool,
                    schedule_end: float = 44.0) -> np.ndarray:
    """The expert's TCP target at (fractional) frame ``t``: piecewise-linear between waypoints, or
    (``smooth``) that path averaged over [t - w/2, t + w/2], which spreads each corner's velocity
    change over w frames: w = SMOOTH_WIDTH at the task's own length (``schedule_end`` + 1
    frames), times the cube of the stretch for other lengths (a compressed schedule's corners
    are closer: with a 2-frame window insert's 30-frame expert descends before it is over the
    hole and jams; 0.9 frames keeps it)."""
    if not smooth:
        return np.array([np.interp(t, frames, pts[:, k]) for k in range(3)])
    w = SMOOTH_WIDTH * ((frames[-1] - frames[0]) / schedule_end) ** 3
    s = np.clip(t + np.linspace(-w / 2, w / 2, 17), frames[0], frames[-1])
    return np.array([np.interp(s, frames, pts[:, k]).mean() for k in range(3)])


def executed_grip(command, threshold: float | None):
    """The gripper command the hand carries out (scalar or array): clipped to [0, 1], and with a
    binary hand (``SimTask.grip_threshold``) 1 above the threshold and 0 otherwise."""
    grip = np.clip(command, 0.0, 1.0)
    return grip if threshold is None else (grip > threshold).astype(np.float64)


def phase_frames(task: str, length: int) -> dict:
    """Frame numbers of the schedule's landmarks (for failure onsets), e.g. where pressing or
    inserting starts and ends."""
    frames, _, _ = plan(task, np.array([length, 0, 0, 0, 0, 0]))
    f = np.round(frames).astype(int)
    return {name: int(f[i]) for name, i in get(task).phases.items()}


class SimEnv:
    """One task's scene with delta end-effector control at :data:`FPS` frames per second.

    ``step(action)`` takes a CONTRACT §2 action: 3 position and 3 rotation (extrinsic xyz Euler)
    increments of the commanded TCP pose in the base frame, and a gripper command in [0, 1]
    (1 = closed); damped-least-squares IK turns the commanded pose into joint targets for the
    position-controlled joints.
    """

    def __init__(self, task: str, *, size: int = 96, render: bool = True):
        import mujoco

        from tacodata.sim.scene import scene_xml

        self.spec = get(task)
        self.task, self.size = task, int(size)
        self.model = mujoco.MjModel.from_xml_string(scene_xml(task, self.size))
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        if render:
            try:
                self._renderer = mujoco.Renderer(self.model, self.size, self.size)
            except Exception as exc:  # no usable GL: say what to do instead of a traceback
                raise TacoError(f"sim: cannot render offscreen with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                                f"({exc}); install Mesa's EGL (libegl1 libgl1-mesa-dri) or OSMesa (libosmesa6) "
                                "and set MUJOCO_GL=egl or osmesa") from None
        m = self.model
        self._sens = {n: m.sensor(n).adr[0] for n in ("left_f", "left_t", "right_f", "right_t")}
        self._arm_q = np.array([m.joint(f"fr3_joint{i}").qposadr[0] for i in range(1, 8)])
        self._fingers = np.array([m.joint(f"{s}_finger").qposadr[0] for s in ("left", "right")])
        self._pads = {self.geom_id("left_pad"), self.geom_id("right_pad")}
        self._tcp = m.site("tcp").id
        self.obj = m.joint(self.spec.object_joint).qposadr[0]     # qpos address of the object's free joint
        self.handles = self.spec.bind(self)
        self._params: np.ndarray | None = None

    def geom_id(self, name: str) -> int:
        import mujoco

        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def close(self) -> None:
        """Free the offscreen GL context now rather than at garbage collection."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- state ------------------------------------------------------------------------------
    @property
    def ud(self) -> np.ndarray:
        return self.data.userdata

    @property
    def t(self) -> int:
        return int(round(self.ud[U_T]))

    @property
    def length(self) -> int:
        return int(self.ud[U_PARAMS][0])

    def commanded_pose(self) -> np.ndarray:
        """The commanded TCP pose (4x4, base frame) that the next action increments."""
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = _quat_to_mat(self.ud[U_QUAT]), self.ud[U_POS]
        return pose

    def get_state(self) -> np.ndarray:
        """The full integration state (float64), enough to restore this frame exactly."""
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        out = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, out, spec)
        return out

    def set_state(self, state: np.ndarray) -> None:
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        n = mujoco.mj_stateSize(self.model, spec)
        if state.shape != (n,) or not np.isfinite(state).all():
            raise TacoError(f"sim: a {self.task} state has {n} finite values, got {state.shape}")
        mujoco.mj_setState(self.model, self.data, state, spec)
        self._sync_model()
        mujoco.mj_forward(self.model, self.data)
        if self._params is None or not np.array_equal(self._params, self.ud[U_PARAMS]):
            self._params = self.ud[U_PARAMS].copy()
            self._plan = plan(self.task, self._params)

    def reset(self, seed: int, length: int | None = None, schedule: str = "smooth") -> None:
        """Objects placed at seeded random positions, arm at the start pose, frame 0.
        ``schedule``: the expert's, ``smooth`` (default) or ``linear`` (datasets written before
        the smooth schedule; the scene of a seed is the same under both)."""
        import mujoco

        from tacodata.robot import ik

        length = self.spec.schedule_end + 1 if length is None else int(length)
        if length < 20:
            raise TacoError(f"sim: episode length must be at least 20 frames, got {length}")
        if schedule not in SCHEDULES:
            raise TacoError(f"sim: schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
        rng = np.random.default_rng(seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        params = np.zeros(20)
        params[0] = length
        self.spec.place(self, rng, params)
        params[P_SCHEDULE] = SCHEDULES[schedule]
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R_DOWN, START_POS
        q, ok = ik(pose)
        if not ok:
            raise TacoError("sim: the start pose is out of reach")
        d.qpos[self._arm_q] = q
        d.qpos[self._fingers] = 0.04
        d.ctrl[:7], d.ctrl[7:9] = q, 0.04
        self.ud[U_T] = 0
        self.ud[U_POS] = START_POS
        self.ud[U_QUAT] = _mat_to_quat(R_DOWN)
        self.ud[U_GRIP] = 0
        self.ud[U_PARAMS] = params
        self._params = None
        mujoco.mj_forward(m, d)
        self.set_state(self.get_state())

    def _sync_model(self) -> None:
        """Model fields that follow the state (the task's: a hole's position, a mark's colour)."""
        self.spec.sync_model(self)

    # --- observation --------------------------------------------------------------------------
    def tactile(self) -> np.ndarray:
        """12-D: per pad, the force and torque the pad exerts on what it touches, in the pad frame
        (x along the finger towards its tip, z the pad normal into the grasp); N and N·m."""
        s = self.data.sensordata
        parts = [s[self._sens[k]:self._sens[k] + 3] for k in ("left_f", "left_t", "right_f", "right_t")]
        return np.concatenate(parts)

    def state(self) -> np.ndarray:
        """7 joint angles and the gripper opening (m, both fingers)."""
        d = self.data
        return np.concatenate([d.qpos[self._arm_q], [d.qpos[self._fingers].sum()]])

    def render(self) -> np.ndarray:
        """The front camera image, (size, size, 3) uint8."""
        if self._renderer is None:
            raise TacoError("sim: this environment was made with render=False (or closed)")
        self._sync_model()
        self._renderer.update_scene(self.data, camera="front")
        return self._renderer.render().copy()

    def metrics(self) -> dict:
        """Ground truth from the simulator state for outcomes, keyframes and failure onsets: the
        object's position, whether both pads touch it, the TCP, and the task's quantities."""
        d = self.data
        pads_touching = set()
        for i in range(d.ncon):
            c = d.contact[i]
            pads_touching |= {int(c.geom1), int(c.geom2)} & self._pads
        out = {"object": d.qpos[self.obj:self.obj + 3].copy(), "grasped": len(pads_touching) == 2,
               "tcp": d.site_xpos[self._tcp].copy()}
        self.spec.contact_metrics(self, out)
        return out

    # --- control ------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        """Apply one frame's delta end-effector action and simulate 1/FPS s."""
        import mujoco

        from tacodata.robot import ik

        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (7,) or not np.isfinite(a).all():
            raise TacoError(f"sim: an action is 7 finite numbers, got {a.shape}")
        m, d, ud = self.model, self.data, self.ud
        pos = np.clip(ud[U_POS] + a[:3], *WORKSPACE)
        rot = euler_to_mat(a[3:6]) @ _quat_to_mat(ud[U_QUAT])
        grip = float(executed_grip(a[6], self.spec.grip_threshold))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot, pos
        q, _ = ik(pose, d.qpos[self._arm_q], iters=30)
        ud[U_POS], ud[U_QUAT], ud[U_GRIP] = pos, _mat_to_quat(rot), grip
        d.ctrl[:7] = q
        d.ctrl[7:9] = 0.04 * (1.0 - grip)
        for _ in range(SUBSTEPS):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        self.spec.after_step(self)
        ud[U_T] += 1

    def retry_frame(self) -> float:
        """The schedule frame a correction from this frame starts the expert at: the task's retry
        landmark (:attr:`SimTask.retry`) when this frame is past it and the task's work is not
        done (the expert goes back and does that part again), else this frame."""
        if self.spec.retry is None:
            return float(self.t)
        start = self._plan[0][self.spec.phases[self.spec.retry]]
        return float(start) if self.t > start and not self.spec.done(self.metrics()) else float(self.t)

    def expert_action(self, offset: np.ndarray | None = None, frame: float | None = None,
                      servo: bool = True) -> np.ndarray:
        """The scripted expert's action now: towards the next waypoint (plus ``offset`` m, which
        the perturbed policy uses), upright gripper, scheduled gripper command. ``frame``: the
        schedule's frame to act from instead of the episode's (a re-timed correction).
        ``servo``: let the task correct the target from what the fingertips feel
        (:meth:`SimTask.servo`; the scripted base policy passes False)."""
        return self.action_towards(self.expert_target(offset, frame, servo), self.scheduled_grip(frame))

    def expert_target(self, offset: np.ndarray | None = None, frame: float | None = None,
                      servo: bool = True) -> np.ndarray:
        """The TCP position :meth:`expert_action` commands towards (same arguments)."""
        frames, pts, _ = self._plan
        t1 = self._next_frame(frame)
        target = schedule_target(frames, pts, t1, smooth=self._params[P_SCHEDULE] == SCHEDULES["smooth"],
                                 schedule_end=self.spec.schedule_end)
        if offset is not None:
            target = target + offset
        if servo:
            target = self.spec.servo(self, target, t1)
        return target

    def action_towards(self, target: np.ndarray, grip: float, max_step: float = MAX_STEP) -> np.ndarray:
        """The action that moves the commanded TCP towards ``target`` (at most ``max_step`` m),
        upright gripper, gripper command ``grip``."""
        delta = target - self.ud[U_POS]
        n = np.linalg.norm(delta)
        if n > max_step:
            delta *= max_step / n
        rot = mat_to_euler(R_DOWN @ _quat_to_mat(self.ud[U_QUAT]).T)
        return np.concatenate([delta, rot, [grip]])

    def grasp_frames(self) -> tuple[float, float]:
        """The schedule frames the expert is above the object (``grasp_above``) and closes the
        gripper on it (``grasp_closed``)."""
        frames, ph = self._plan[0], self.spec.phases
        return float(frames[ph["grasp_above"]]), float(frames[ph["grasp_closed"]])

    def scheduled_grip(self, frame: float | None = None) -> float:
        """The expert's scheduled gripper command for its next action (1 closed, 0 open), from
        this frame or from schedule frame ``frame``."""
        frames, _, grips = self._plan
        t1 = self._next_frame(frame)
        return float(grips[np.searchsorted(frames, t1, side="right") - 1] if t1 < frames[-1] else grips[-1])

    def _next_frame(self, frame: float | None) -> float:
        """The schedule frame the next action heads for: one past this frame (or ``frame``), at
        most the schedule's last."""
        return min((self.t if frame is None else frame) + 1, self._plan[0][-1])


def recorded_task(ds) -> str | None:
    """The simulated task a dataset was recorded in, from its ``sim.json`` sidecar (``tacodata sim``
    writes it and every stage carries it on); None for a dataset that was not simulated. Tasks can
    share an instruction (the spring, servo and press boards do), so this, not the instruction,
    says which scene and which expert a frame belongs to."""
    path = ds.sidecar_path("sim.json")
    return str(read_json(path)["task"]) if path.is_file() else None


def restore_frame(ds, index: int, *, size: int | None = None, render: bool = True) -> SimEnv:
    """:func:`restore` at global frame ``index`` of a dataset written by ``tacodata sim`` (or
    derived from one): the task comes from its ``sim.json`` sidecar, the image size from the
    dataset unless ``size`` is given."""
    path = ds.sidecar_path("sim.json")
    if not path.is_file() or "observation.sim_state" not in ds.features:
        raise TacoError(f"{ds.root}: not a simulator dataset (no {path.relative_to(ds.root)} or observation.sim_state)")
    if not 0 <= index < ds.num_frames:
        raise TacoError(f"{ds.root}: frame {index} is outside 0..{ds.num_frames - 1}")
    meta = read_json(path)
    states = ds.column("observation.sim_state")
    return restore(meta["task"], states[index], size=size or int(meta.get("size", 96)), render=render)


def restore(task: str, sim_state: np.ndarray, *, size: int = 96, render: bool = True) -> SimEnv:
    """A :class:`SimEnv` at a stored ``observation.sim_state`` frame: ``env.expert_action()``,
    ``env.step(a)``, ``env.render()``, ``env.tactile()`` and ``env.state()`` continue from there
    exactly as the recorded episode did."""
    env = SimEnv(task, size=size, render=render)
    env.set_state(sim_state)
    return env

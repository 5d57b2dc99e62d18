"""The simulated FR3 environment: task scenes, delta end-effector control, the scripted expert
and the perturbed base policy.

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

from tacodata.errors import TacoError

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS = {
    "wipe_whiteboard": "pick up the eraser and wipe the blue mark off the whiteboard",
    "insert": "pick up the green peg and insert it into the square hole",
}
FPS = 10
SUBSTEPS = 50                    # 2 ms physics steps per 100 ms frame
DEFAULT_LENGTH = 45
MAX_STEP = 0.06                  # m per frame the expert commands at most (0.6 m/s)
WORKSPACE = (np.array([0.2, -0.45, 0.0]), np.array([0.8, 0.45, 0.5]))   # box for the commanded TCP
R_DOWN = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])   # TCP z down, fingers closing along world x
START_POS = np.array([0.42, -0.02, 0.25])
WIPE_THRESHOLD = 8.0             # N of eraser-board normal force below which the mark does not fade
WIPE_DEPTH = 0.005               # m the expert commands below first contact

# userdata layout
U_T, U_POS, U_QUAT, U_GRIP, U_PARAMS, U_MEM = 0, slice(1, 4), slice(4, 8), 8, slice(10, 30), slice(30, 50)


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
    """The expert's waypoints (frames, TCP positions, gripper commands) from the plan parameters."""
    length = int(params[0])
    if task == "wipe_whiteboard":
        from tacodata.sim.scene import BOARD_HALF, ERASER_HALF

        ex, ey, mx = params[1], params[2], params[3]
        grasp = 2 * ERASER_HALF[2] - 0.014
        contact = 2 * BOARD_HALF[2] + 2 * ERASER_HALF[2] - 0.014
        press = contact - WIPE_DEPTH
        pts = [(0, *START_POS, 0), (8, ex, ey, grasp + 0.08, 0), (13, ex, ey, grasp, 0), (16, ex, ey, grasp, 1),
               (20, ex, ey, grasp + 0.07, 1), (27, mx, -0.16, contact + 0.03, 1), (31, mx, -0.16, press, 1),
               (41, mx, 0.16, press, 1), (44, mx, 0.16, contact + 0.06, 1)]
    elif task == "insert":
        from tacodata.sim.scene import HOLE_TOP, PEG_HALF

        px, py, hx, hy = params[1:5]
        grasp = 2 * PEG_HALF[2] - 0.014
        below = 2 * PEG_HALF[2] - 0.014           # TCP height above the peg's bottom
        pts = [(0, *START_POS, 0), (8, px, py, grasp + 0.08, 0), (13, px, py, grasp, 0), (16, px, py, grasp, 1),
               (21, px, py, 0.2, 1), (29, hx, hy, HOLE_TOP + below + 0.02, 1),
               (32, hx, hy, HOLE_TOP + below + 0.005, 1), (42, hx, hy, below + 0.015, 1),
               (44, hx, hy, below + 0.015, 1)]
    else:
        raise TacoError(f"sim: unknown task {task!r} (known: {', '.join(TASKS)})")
    pts = np.array(pts, dtype=float)
    frames = np.round(pts[:, 0] * (length - 1) / 44.0)
    frames = np.maximum.accumulate(frames + np.arange(len(frames)) * 1e-3)   # keep them increasing
    return frames, pts[:, 1:4], pts[:, 4]


def phase_frames(task: str, length: int) -> dict:
    """Frame numbers of the schedule's landmarks (for failure onsets): where pressing or
    inserting starts and ends."""
    frames, _, _ = plan(task, np.array([length, 0, 0, 0, 0, 0]))
    f = np.round(frames).astype(int)
    if task == "wipe_whiteboard":
        return {"grasp_closed": int(f[3]), "press": int(f[6]), "wipe_end": int(f[7])}
    return {"grasp_closed": int(f[3]), "insert": int(f[6]), "insert_end": int(f[7])}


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

        if task not in TASKS:
            raise TacoError(f"sim: unknown task {task!r} (known: {', '.join(TASKS)})")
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
        gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        self._pads = {gid("left_pad"), gid("right_pad")}
        self._tcp = m.site("tcp").id
        if task == "wipe_whiteboard":
            from tacodata.sim.scene import MARK_CELLS

            self._board = gid("board")
            self._eraser = {gid("eraser"), gid("eraser_felt")}
            self._felt = gid("eraser_felt")
            self._marks = [gid(f"mark{i}") for i in range(MARK_CELLS)]
            self._mark_rgba = m.geom_rgba[self._marks[0]].copy()
            self._board_rgba = m.geom_rgba[self._board].copy()
            self._obj = m.joint("eraser").qposadr[0]
        else:
            self._peg = gid("peg")
            blk = m.body("block").id
            self._block = {g for g in range(m.ngeom) if m.geom_bodyid[g] == blk}
            self._obj = m.joint("peg").qposadr[0]
            self._hole_body = blk
        self._params: np.ndarray | None = None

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

    def reset(self, seed: int, length: int | None = None) -> None:
        """Objects placed at seeded random positions, arm at the start pose, frame 0."""
        import mujoco

        from tacodata.robot import ik

        length = DEFAULT_LENGTH if length is None else int(length)
        if length < 20:
            raise TacoError(f"sim: episode length must be at least 20 frames, got {length}")
        rng = np.random.default_rng(seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        params = np.zeros(20)
        params[0] = length
        if self.task == "wipe_whiteboard":
            ex, ey, mx = 0.40 + rng.uniform(-0.02, 0.02), -0.27 + rng.uniform(-0.02, 0.02), 0.55
            d.qpos[self._obj:self._obj + 3] = (ex, ey, d.qpos[self._obj + 2])
            params[1:4] = ex, ey, mx
            self.ud[U_MEM][:len(self._marks)] = 1.0
        else:
            px, py = 0.45 + rng.uniform(-0.02, 0.02), -0.15 + rng.uniform(-0.02, 0.02)
            hx, hy = 0.56 + rng.uniform(-0.02, 0.02), 0.12 + rng.uniform(-0.02, 0.02)
            d.qpos[self._obj:self._obj + 3] = (px, py, d.qpos[self._obj + 2])
            m.body_pos[self._hole_body][:2] = hx, hy
            params[1:5] = px, py, hx, hy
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
        """Model fields that follow the state: the hole's position, the mark's colour."""
        if self.task == "insert":
            self.model.body_pos[self._hole_body][:2] = self.ud[U_PARAMS][3:5]
        else:
            for i, g in enumerate(self._marks):
                a = float(np.clip(self.ud[U_MEM][i], 0, 1))
                self.model.geom_rgba[g] = a * self._mark_rgba + (1 - a) * self._board_rgba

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
        """Ground truth from the simulator state for outcomes, keyframes and failure onsets."""
        import mujoco

        m, d = self.model, self.data
        obj = d.qpos[self._obj:self._obj + 3].copy()
        pads_touching = set()
        out = {"object": obj}
        normal, lateral, contact = 0.0, np.zeros(2), False
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g = {int(c.geom1), int(c.geom2)}
            if g & self._pads:
                pads_touching |= g & self._pads
            if self.task == "wipe_whiteboard" and self._board in g and g & self._eraser:
                mujoco.mj_contactForce(m, d, i, f6)
                normal += abs(f6[0])
                contact = True
            if self.task == "insert" and self._peg in g and g & self._block:
                mujoco.mj_contactForce(m, d, i, f6)
                frame = c.frame.reshape(3, 3)
                world = frame.T @ f6[:3]
                lateral += world[:2]
                contact = True
        out["grasped"] = len(pads_touching) == 2
        out["contact"] = contact
        out["tcp"] = d.site_xpos[self._tcp].copy()
        if self.task == "wipe_whiteboard":
            out["mark_x"] = float(self.ud[U_PARAMS][3])
            out["normal_force"] = normal
            out["erased"] = float(1 - np.mean(np.clip(self.ud[U_MEM][:len(self._marks)], 0, 1)))
        else:
            from tacodata.sim.scene import PEG_HALF

            out["peg_bottom"] = float(obj[2] - PEG_HALF[2])
            out["hole_error"] = float(np.linalg.norm(obj[:2] - self.ud[U_PARAMS][3:5]))
            out["lateral_force"] = float(np.linalg.norm(lateral))
            out["hole"] = self.ud[U_PARAMS][3:5].copy()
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
        grip = float(np.clip(a[6], 0.0, 1.0))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot, pos
        q, _ = ik(pose, d.qpos[self._arm_q], iters=30)
        ud[U_POS], ud[U_QUAT], ud[U_GRIP] = pos, _mat_to_quat(rot), grip
        d.ctrl[:7] = q
        d.ctrl[7:9] = 0.04 * (1.0 - grip)
        for _ in range(SUBSTEPS):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        if self.task == "wipe_whiteboard":
            self._erase()
        ud[U_T] += 1

    def _erase(self) -> None:
        """Cells under the eraser's felt fade when the normal force exceeds the threshold."""
        from tacodata.sim.scene import ERASER_HALF, MARK_CELLS, MARK_HALF_LEN

        met = self.metrics()
        if met["normal_force"] < WIPE_THRESHOLD:
            return
        fade = min(1.0, (met["normal_force"] - WIPE_THRESHOLD) / WIPE_THRESHOLD)
        d = self.data
        pos, rot = d.geom_xpos[self._felt], d.geom_xmat[self._felt].reshape(3, 3)
        step = 2 * MARK_HALF_LEN / MARK_CELLS
        bx = self.ud[U_PARAMS][3]
        for i in range(MARK_CELLS):
            local = rot.T @ (np.array([bx, -MARK_HALF_LEN + step * (i + 0.5), pos[2]]) - pos)
            if abs(local[0]) < ERASER_HALF[0] + 0.01 and abs(local[1]) < ERASER_HALF[1]:
                self.ud[U_MEM][i] *= 1.0 - 0.75 * fade

    def expert_action(self, offset: np.ndarray | None = None) -> np.ndarray:
        """The scripted expert's action now: towards the next waypoint (plus ``offset`` m, which
        the perturbed policy uses), upright gripper, scheduled gripper command."""
        frames, pts, grips = self._plan
        t1 = min(self.t + 1, frames[-1])
        target = np.array([np.interp(t1, frames, pts[:, k]) for k in range(3)])
        if offset is not None:
            target = target + offset
        grip = grips[np.searchsorted(frames, t1, side="right") - 1] if t1 < frames[-1] else grips[-1]
        delta = target - self.ud[U_POS]
        n = np.linalg.norm(delta)
        if n > MAX_STEP:
            delta *= MAX_STEP / n
        rot = mat_to_euler(R_DOWN @ _quat_to_mat(self.ud[U_QUAT]).T)
        return np.concatenate([delta, rot, [grip]])


def restore_frame(ds, index: int, *, size: int | None = None, render: bool = True) -> SimEnv:
    """:func:`restore` at global frame ``index`` of a dataset written by ``tacodata sim`` (or
    derived from one): the task comes from ``meta/tacodata/sim.json``, the image size from the
    dataset unless ``size`` is given."""
    from tacodata.dataset.layout import read_json

    path = ds.root / "meta" / "tacodata" / "sim.json"
    if not path.is_file() or "observation.sim_state" not in ds.features:
        raise TacoError(f"{ds.root}: not a simulator dataset (no meta/tacodata/sim.json or observation.sim_state)")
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

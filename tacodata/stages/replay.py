"""replay: execute candidates' joint trajectories on the MuJoCo FR3 (the paper's Replay Pass).

Each sampled candidate's joint trajectory (the filter's continuous IK solution of its commanded
TCP trajectory, from the anchor's recorded configuration) is tracked by the FR3's
position-controlled joints, one frame per 1/fps s, with the candidate's gripper commands.

The scene: when the anchors' dataset carries ``observation.sim_state`` (found through the
lineage: the dataset imagine read), the anchor's full scene is restored from it — objects, the
grasped one in the gripper, the hole where it was — through :func:`tacodata.sim.restore`.
Without it, the arm and the table alone (the report says so). The task comes from the episode's
instruction; an instruction that is not a simulated task's is an error unless ``scene`` names
one (a task, or ``table`` for the arm and table alone).

A candidate passes when

- no arm link or the hand touches anything but the arm, and no finger or pad touches the table
  or the floor (fingers and pads may touch objects: that is manipulation);
- no two arm parts touch that do not already touch at the home pose, except finger and pad
  against finger and pad of the other side, and a pad against the held object, while the
  gripper is commanded closed (a grasp, not a self-collision);
- the TCP stays within ``tol_tracking`` (m) of its command (of the commanded path from the
  previous frame's command to this one's: position control lags by up to one frame) while the
  gripper and what it holds move freely, and within ``TOL_CONTACT`` while they touch the scene
  (there the command may lead the arm: a wipe presses below the board's surface, a jammed peg
  stops the hand; driving a held object into the table does not pass).

The replay scene enables collisions for the arm's links, which the data-collection scene leaves
visual-only.

**Tactile consistency** (when the scene is restored): the candidate's actions
(``action.commanded`` where the generator recorded the commands it executed, else ``action``)
are executed from the anchor's state by the simulator's own controller (:meth:`SimEnv.step`,
in a scene of its own, without the replay's extra collisions), and the pads' 12-D wrench it
produces each frame is compared with the candidate's ``observation.tactile``: a frame ≥ 1 with a
channel further than ``tactile_tol`` of that channel's real range (0.1–99.9 % quantiles of the
anchors' dataset) from the physics is a ``tactile mismatch``. Frame 0 is the real anchor frame
and is not judged. Contact physics is chaotic (0.1 mm of command moves the wrench by up to 0.7
(insert) and 2.3 (wipe) of a channel's range, benchmarks/RESULTS-validity.md), so the check holds only
through the same controller from the same state; it cannot run without a restored scene, and
the report says so for every candidate it did not check.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.dataset.video import VideoWriter
from tacodata.errors import TacoError

SUBSTEPS_PER_SECOND = 500  # the scene's 2 ms timestep
TABLE = "table"
GRIP_CLOSED = 0.5
TOL_CONTACT = 0.04  # m the command may lead the TCP while the gripper or its load touches the scene
# The tactile consistency check, version 1: a channel may differ from the replayed physics by this
# share of its real range. Reproduction error on real episodes is ~1e-7 of the range (calibrate_tactile,
# benchmarks/RESULTS-validity.md); float32 storage of the sim generator's commands makes 2 of 288 wipe
# segments diverge by 0.12 and 0.88. The smallest spike / swap / reversal copy differs by 0.40 / 0.055 /
# 0.11 (wipe); 0.05 is the largest tolerance of the benchmark's sweep that catches >= 95 % of every
# corruption (frozen: 95.1 %).
TACTILE_CHECK_VERSION = 1
TACTILE_TOL = 0.05
CHANNELS = [f"{s}.{a}" for s in ("left", "right") for a in ("fx", "fy", "fz", "tx", "ty", "tz")]


class ReplayCode(StrEnum):
    COLLISION = "collision"
    SELF_COLLISION = "self-collision"
    TRACKING = "tracking"
    NO_TRAJECTORY = "no joint trajectory"
    TACTILE_MISMATCH = "tactile mismatch"


@dataclass
class ReplayResult:
    passed: bool
    reason: str
    max_tracking_error: float
    frames: np.ndarray | None = None
    code: ReplayCode | None = None
    tactile: np.ndarray | None = None  # (frames replayed, 12) the pads' wrench, when asked and restored


def arm_table_xml(size: int = 64) -> str:
    """MJCF of the FR3 on its table with nothing else: the replay scene without a simulator state."""
    from tacodata.robot import mjcf_arm

    bodies, acts, sensors = mjcf_arm()
    return f"""<mujoco model="fr3_table">
<compiler angle="radian" autolimits="true"/>
<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>
<visual><global offwidth="{max(size, 64)}" offheight="{max(size, 64)}"/><quality shadowsize="0"/></visual>
<worldbody>
  <light pos="0.6 -0.4 1.5" dir="-0.2 0.3 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
  <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.3 0.32 0.35 1"/>
  <geom name="table" type="box" size="0.55 0.6 0.02" pos="0.45 0 -0.02" rgba="0.42 0.33 0.25 1"/>
  <camera name="front" pos="1.02 0 0.42" xyaxes="0 1 0 -0.3 0 0.95" fovy="50"/>
  <body name="base" pos="0 0 0">{bodies}</body>
</worldbody>
<actuator>{acts}</actuator>
<sensor>{sensors}</sensor>
</mujoco>"""


class Replayer:
    """A replay scene, reused across candidates: ``table`` (arm and table alone) or a simulated
    task's, restored per candidate from its anchor's ``observation.sim_state``."""

    def __init__(self, scene: str = TABLE, *, fps: int = 10, tol_tracking: float = 0.02, render_size: int = 0,
                 sim_state: np.ndarray | None = None, tol_contact: float = TOL_CONTACT):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        from tacodata.robot import FR3_HOME

        self.mj, self.scene = mujoco, scene
        self.env = None
        if scene == TABLE:
            self.model = mujoco.MjModel.from_xml_string(arm_table_xml(max(64, render_size)))
            self.data = mujoco.MjData(self.model)
        else:
            if sim_state is None:
                raise TacoError(f"replay: the {scene} scene needs an anchor's observation.sim_state")
            from tacodata.sim import restore

            self.env = restore(scene, np.asarray(sim_state, dtype=np.float64), render=False)
            self.model, self.data = self.env.model, self.env.data
        self.fps, self.tol, self.tol_contact = fps, tol_tracking, tol_contact
        m = self.model
        self.substeps = max(1, round(SUBSTEPS_PER_SECOND / fps))
        self.arm_q = np.array([m.joint(f"fr3_joint{i}").qposadr[0] for i in range(1, 8)])
        self.fingers = np.array([m.joint(f"{s}_finger").qposadr[0] for s in ("left", "right")])
        self.finger_act = np.array([m.actuator(f"{s}_finger_act").id for s in ("left", "right")])
        self.arm_act = np.array([m.actuator(f"act{i}").id for i in range(1, 8)])
        self.tcp = m.site("tcp").id
        body = lambda n: m.body(n).id  # noqa: E731
        link_bodies = {body(f"fr3_link{i}") for i in range(1, 8)} | {body("hand")}
        side = {body(f"{s}_{p}"): s for s in ("left", "right") for p in ("finger", "pad")}
        self.side = {g: side[int(m.geom_bodyid[g])] for g in range(m.ngeom) if int(m.geom_bodyid[g]) in side}
        self.gripper_geoms = set(self.side)
        self.link_geoms = {g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in link_bodies}
        self.arm_geoms = self.link_geoms | self.gripper_geoms
        for g in self.arm_geoms:  # make every arm part collide (the data scene keeps links visual-only)
            m.geom_contype[g] |= 2
            m.geom_conaffinity[g] |= 2
        self.ground = {g for g in (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("table", "floor"))
                       if g >= 0}
        for g in range(m.ngeom):  # the scene collides with the links too
            if g not in self.arm_geoms:
                m.geom_conaffinity[g] |= 2
                m.geom_contype[g] |= 2
        self._initial = self.env.get_state() if self.env is not None else None
        self._excluded: set = set()
        self._excluded = self._home_pairs(FR3_HOME)
        self.renderer = mujoco.Renderer(m, render_size, render_size) if render_size else None

    def _home_pairs(self, q_home: np.ndarray) -> set:
        """Arm-arm geom pairs that touch at the open home pose: part of the arm's shape."""
        mj, m, d = self.mj, self.model, self.data
        saved = d.qpos.copy()
        d.qpos[self.arm_q] = q_home
        d.qpos[self.fingers] = 0.04
        mj.mj_forward(m, d)
        pairs = {pair for pair, _ in self._contacts() if pair[0] in self.arm_geoms and pair[1] in self.arm_geoms}
        d.qpos[:] = saved
        mj.mj_forward(m, d)
        return pairs

    def _reset(self, q0: np.ndarray, grip: float, sim_state: np.ndarray | None) -> None:
        mj, m, d = self.mj, self.model, self.data
        if self.env is not None and sim_state is not None:
            self.env.set_state(sim_state)  # the anchor exactly: arm (moving as it was), gripper, objects
            return
        if self.env is not None:
            self.env.set_state(self._initial)
        else:
            mj.mj_resetData(m, d)
            d.qpos[self.fingers] = 0.04 * (1 - grip)
        d.qpos[self.arm_q] = q0
        d.qvel[:] = 0
        d.ctrl[self.arm_act] = q0
        d.ctrl[self.finger_act] = d.qpos[self.fingers]
        mj.mj_forward(m, d)

    def _contacts(self):
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            pair = tuple(sorted((int(c.geom1), int(c.geom2))))
            yield pair, float(c.dist)

    def _name(self, geom: int) -> str:
        return self.mj.mj_id2name(self.model, self.mj.mjtObj.mjOBJ_GEOM, int(geom)) or self._body(geom)

    def _body(self, geom: int) -> str:
        return self.mj.mj_id2name(self.model, self.mj.mjtObj.mjOBJ_BODY, int(self.model.geom_bodyid[geom]))

    def _step_check(self, closed: bool) -> tuple[tuple[ReplayCode, str] | None, bool]:
        """(the first forbidden contact, whether the gripper or what it holds touches the scene)."""
        touching = [(g1, g2) for (g1, g2), dist in self._contacts() if dist <= 0]
        bid = self.model.geom_bodyid
        held = set()  # bodies the pads touch: a grasped object moves with the hand
        for g1, g2 in touching:
            for a, b in ((g1, g2), (g2, g1)):
                if a in self.gripper_geoms and b not in self.arm_geoms and b not in self.ground:
                    held.add(int(bid[b]))
        constrained = False
        for g1, g2 in touching:
            a1, a2 = g1 in self.arm_geoms, g2 in self.arm_geoms
            if a1 and a2:
                if (g1, g2) in self._excluded:
                    continue
                if closed and g1 in self.gripper_geoms and g2 in self.gripper_geoms and self.side[g1] != self.side[g2]:
                    continue
                return (ReplayCode.SELF_COLLISION, f"{self._body(g1)} with {self._body(g2)}"), constrained
            if a1 or a2:
                arm, other = (g1, g2) if a1 else (g2, g1)
                if other in self.ground:
                    return (ReplayCode.COLLISION, f"{self._body(arm)} with the {self._name(other)}"), constrained
                if arm in self.link_geoms:
                    return (ReplayCode.COLLISION, f"{self._body(arm)} with {self._name(other)}"), constrained
                continue  # a finger or pad on an object: manipulation
            # two scene geoms: the held object against the world constrains the hand
            if int(bid[g1]) in held or int(bid[g2]) in held:
                if not (int(bid[g1]) in held and int(bid[g2]) in held):
                    constrained = True
        return None, constrained

    def run(self, qs: np.ndarray, commanded_tcp: np.ndarray, grip: np.ndarray | None = None,
            render: bool = False, sim_state: np.ndarray | None = None, tactile: bool = False) -> ReplayResult:
        """Track joint targets ``qs`` (T, 7); ``commanded_tcp`` (T, 3) is what the TCP should reach;
        ``grip`` (T,) the gripper commands (1 = closed), action s moving frame s to s + 1.
        ``tactile``: also record the pads' wrench each frame (restored scenes only; it updates the
        frame's kinematics, so the tracking error is measured at the frame's end, not 2 ms before)."""
        mj, m, d = self.mj, self.model, self.data
        grip = np.zeros(len(qs)) if grip is None else np.clip(np.asarray(grip, float), 0, 1)
        self._reset(qs[0], float(grip[0]), sim_state)
        frames = [] if render and self.renderer is not None else None
        tactile = [] if tactile and self.env is not None else None
        worst = 0.0
        for s in range(len(qs)):
            constrained = False
            if s > 0:
                g = grip[s - 1]
                d.ctrl[self.arm_act] = qs[s]
                d.ctrl[self.finger_act] = 0.04 * (1 - g)
                closed = g >= GRIP_CLOSED
                for _ in range(self.substeps):
                    mj.mj_step(m, d)
                    hit, touch = self._step_check(closed)
                    constrained |= touch
                    if hit:
                        code, what = hit
                        return ReplayResult(False, f"{code.value}: {what} at frame {s}", worst, self._stack(frames),
                                            code, self._stack(tactile))
            else:
                _, constrained = self._step_check(grip[0] >= GRIP_CLOSED)
            if tactile is not None:
                mj.mj_forward(m, d)  # sensors of the frame's final state (mj_step leaves them one step behind)
                tactile.append(self.env.tactile())
            if frames is not None:
                self.renderer.update_scene(d, camera="front")
                frames.append(self.renderer.render().copy())
            err = _to_segment(d.site_xpos[self.tcp], commanded_tcp[max(0, s - 1)], commanded_tcp[s])
            limit = self.tol_contact if constrained else self.tol
            if not constrained:
                worst = max(worst, err)
            if err > limit:
                where = " in contact" if constrained else ""
                return ReplayResult(False, f"tracking: TCP {err * 1000:.1f} mm from its command{where} at frame {s}",
                                    worst, self._stack(frames), ReplayCode.TRACKING, self._stack(tactile))
        return ReplayResult(True, "", worst, self._stack(frames), tactile=self._stack(tactile))

    @staticmethod
    def _stack(frames):
        return np.stack(frames) if frames else None

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
        if self.env is not None:
            self.env.close()


def _to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from p to the segment a–b: the TCP may lag its command by up to one frame's step."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


# ---- which scene ------------------------------------------------------------------------------------
def scene_of(instruction: str, scene: str | None) -> str:
    """The scene for an episode: ``scene`` when given (a task or ``table``; the dataset's recorded
    task, :func:`tacodata.sim.env.recorded_task`, when it has one), else the one simulated task
    whose instruction it is; an unknown instruction, or one several tasks share, is an error."""
    from tacodata.sim import TASKS

    known = [*TASKS, TABLE]
    if scene is not None:
        if scene not in known:
            raise TacoError(f"replay: --scene {scene!r} is not a scene (known: {', '.join(known)})")
        return scene
    named = [task for task, text in TASKS.items() if text == instruction]
    if len(named) > 1:
        raise TacoError(f"replay: the instruction {instruction!r} is shared by {', '.join(named)} and the dataset has "
                        f"no sim.json to say which; name the scene with --scene")
    if named:
        return named[0]
    raise TacoError(f"replay: the instruction {instruction!r} is not a simulated task's; name the scene with "
                    f"--scene ({', '.join(known)})")


def anchor_source(cands, parent=None):
    """The dataset the candidates' anchors are frames of: ``parent``, else the dataset imagine
    read (through the lineage: kept → candidates → it); None when the lineage does not lead there."""
    if parent is not None:
        return parent
    current = cands
    for _ in range(16):
        lin = current.lineage or {}
        up = td.lineage_parent(current)
        if up is None:
            return None
        up_ds = td.open(up)
        if lin.get("stage") == "imagine":
            return up_ds
        current = up_ds
    return None


def anchor_sim_states(cands, parent=None) -> np.ndarray | None:
    """(E, S) ``observation.sim_state`` of every candidate's anchor frame, or None when the
    anchors' dataset (``parent``, else the dataset imagine read, through the lineage) has none."""
    from tacodata.stages.filter import _parent_rows

    source = anchor_source(cands, parent)
    if source is None or "observation.sim_state" not in source.features:
        return None
    return source.column("observation.sim_state")[_parent_rows(cands, source)]


# ---- tactile consistency: the candidate's tactile against the physics of its actions ----------------
def tactile_scale(ds) -> np.ndarray:
    """(12,) each channel's real range: the 0.1–99.9 % quantiles of ``observation.tactile`` (at
    least 1e-3, so a channel that never moved still has a unit)."""
    x = ds.column("observation.tactile").astype(np.float64)
    return np.maximum(np.quantile(x, 0.999, axis=0) - np.quantile(x, 0.001, axis=0), 1e-3)


class TactilePhysics:
    """The pads' wrench the simulator's own controller produces for a candidate's actions from its
    anchor's state (a scene of its own: the replay's extra collisions change contacts)."""

    def __init__(self, task: str):
        self.task, self.env = task, None

    def run(self, sim_state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(T, 12): frame 0 the anchor's wrench, frame s after actions 0 … s − 1."""
        from tacodata.sim import restore

        if self.env is None:
            self.env = restore(self.task, sim_state, render=False)
        else:
            self.env.set_state(sim_state)
        out = [self.env.tactile()]
        for a in np.asarray(actions, dtype=np.float64)[:-1]:
            self.env.step(a)
            out.append(self.env.tactile())
        return np.array(out)

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def tactile_mismatch(tactile: np.ndarray, physics: np.ndarray, scale: np.ndarray,
                     tol: float = TACTILE_TOL) -> tuple[tuple[int, int, float] | None, float]:
    """((frame, channel, error) of the first frame ≥ 1 with a channel more than ``tol`` of its
    range from the physics, or None; the largest error), errors as shares of ``scale``. Frame 0
    is the real anchor frame; a non-finite value is an infinite error."""
    x, p = np.asarray(tactile, dtype=np.float64), np.asarray(physics, dtype=np.float64)
    if x.shape != p.shape:
        raise TacoError(f"replay: tactile {x.shape} and replayed physics {p.shape} differ in shape")
    err = np.abs(x[1:] - p[1:]) / scale
    err = np.where(np.isfinite(err), err, np.inf)
    worst = float(err.max()) if err.size else 0.0
    bad = np.flatnonzero((err > tol).any(axis=1))
    if bad.size == 0:
        return None, worst
    f = int(bad[0])
    c = int(np.argmax(err[f]))
    return (f + 1, c, float(err[f, c])), worst


def calibrate_tactile(ds, *, horizon: int = 12, step: int = 3, tol: float = TACTILE_TOL) -> dict:
    """The tactile check's reproduction error on real episodes of a simulator dataset: windows of
    ``horizon`` + 1 frames of its demos and of its rollouts before their onset, executed from
    each window's first state with the recorded actions. The document (versioned) has each
    channel's largest error and 99th percentile (shares of its range) and the tolerance in use."""
    ds.require("observation.tactile", "observation.sim_state", "action")
    scale = tactile_scale(ds)
    tac, act, sim = (ds.column(c) for c in ("observation.tactile", "action", "observation.sim_state"))
    side = ds.episodes_sidecar.to_pylist() if ds.episodes_sidecar is not None else []
    rows = {r["episode_index"]: r for r in side}
    from tacodata.sim.env import recorded_task

    physics: dict[str, TactilePhysics] = {}
    recorded = recorded_task(ds)
    errs, used = [], Counter()
    try:
        for e in range(ds.num_episodes):
            r = rows.get(e, {})
            n = int(ds.lengths[e])
            end = r.get("failure_onset") if r.get("outcome") == "failure" else n
            end = n if end is None else int(end)
            task = scene_of(ds.episode_task(e), recorded)
            for t in range(0, end - horizon, step):
                sl = slice(ds.from_index[e] + t, ds.from_index[e] + t + horizon + 1)
                ph = physics.setdefault(task, TactilePhysics(task))   # no scene until its first run
                p = ph.run(sim[sl][0], act[sl])
                errs.append(np.abs(tac[sl][1:].astype(np.float64) - p[1:]) / scale)
                used[r.get("source", "episode")] += 1
    finally:
        for ph in physics.values():
            ph.close()
    if not errs:
        raise TacoError(f"{ds.root}: no window of {horizon + 1} frames before a failure onset to calibrate on")
    err = np.concatenate(errs)
    return {"schema": "tacodata.replay.tactile-consistency", "version": TACTILE_CHECK_VERSION,
            "source": {"dataset": str(Path(ds.root).resolve()), "windows": dict(used), "horizon": horizon,
                       "step": step},
            "channels": CHANNELS, "scale": scale.tolist(),
            "quantiles": {"0.99": np.quantile(err, 0.99, axis=0).tolist(), "max": err.max(axis=0).tolist()},
            "max_error": float(err.max()), "tolerance": tol}


# ---- the stage ----------------------------------------------------------------------------------------
def replay(cands, *, sample: int | None = None, seed: int = 0, render_dir: Path | None = None,
           tol_tracking: float = 0.02, parent=None, scene: str | None = None, progress=None,
           tactile_tol: float = TACTILE_TOL) -> dict:
    """Replay a sample of candidates; the report of CONTRACT's Replay Pass rate, with the tactile
    consistency check where the anchor's scene is restored."""
    from tacodata.stages.filter import KinematicCheck, Workspace, anchor_context, commanded_poses

    cands.require("action")
    if not (np.isfinite(tactile_tol) and 0 < tactile_tol):
        raise TacoError(f"replay: the tactile tolerance is a positive share of a channel's range, got {tactile_tol}")
    n = cands.num_episodes
    order = np.arange(n)
    if sample is not None:
        if sample < 1:
            raise TacoError(f"--sample must be at least 1, got {sample}")
        order = np.sort(np.random.default_rng(seed).permutation(n)[:sample])
    source = anchor_source(cands, parent) if scene != TABLE else None   # the anchors' dataset, walked once
    if scene is None and source is not None:   # the task the anchors were recorded in: tasks can share an instruction
        from tacodata.sim.env import recorded_task

        scene = recorded_task(source)
    scenes_of = {int(e): scene_of(cands.episode_task(int(e)), scene) for e in order}  # errors before any work
    q0, _ = anchor_context(cands, parent)
    states = None
    if any(s != TABLE for s in scenes_of.values()):
        states = anchor_sim_states(cands, source) if source is not None else None
    action_space = (cands.robot or {}).get("action_space", "delta_ee")
    chk = KinematicCheck(fps=cands.fps, workspace=Workspace.parse("-10,10,-10,10,-10,10"), command_margin=0.0,
                         cartesian=False)
    actions = cands.column("action")
    # the tactile check: the commands that made the candidate when the generator recorded them
    tac_actions = "action.commanded" if "action.commanded" in cands.features else "action"
    has_tactile = "observation.tactile" in cands.features
    check_tactile = states is not None and has_tactile and "observation.tactile" in source.features
    tactile = cands.column("observation.tactile") if check_tactile else None
    commanded = cands.column(tac_actions) if check_tactile else None
    scale = tactile_scale(source) if check_tactile else None
    replayers: dict[str, Replayer] = {}
    physics: dict[str, TactilePhysics] = {}
    size = 128 if render_dir else 0
    results = []
    used = {"restored": 0, "table": 0}
    tac_count = Counter()
    if render_dir:
        Path(render_dir).mkdir(parents=True, exist_ok=True)
    try:
        for e in (order if progress is None else progress(order)):
            e = int(e)
            name = scenes_of[e] if states is not None else TABLE
            state = states[e] if states is not None and name != TABLE else None
            rep = replayers.get(name)
            if rep is None:
                rep = replayers[name] = Replayer(name, fps=cands.fps, tol_tracking=tol_tracking, render_size=size,
                                                 sim_state=state)
            used["restored" if state is not None else "table"] += 1
            sl = cands.episode_slice(e)
            act = actions[sl]
            reason, qs = chk.check(q0[e], act, action_space)
            row = {"episode_index": e, "task": scenes_of[e], "scene": "restored" if state is not None else TABLE}
            if reason is not None and not reason.code.value.startswith("joint"):
                row.update(passed=False, reason=f"{ReplayCode.NO_TRAJECTORY.value} ({reason})",
                           code=ReplayCode.NO_TRAJECTORY.value, max_tracking_error_m=None)
            else:
                tcp = commanded_poses(chk.tcp(q0[e]), act, action_space)[:, :3, 3]
                res = rep.run(qs, tcp, act[:, 6], render=bool(render_dir), sim_state=state)
                row.update(passed=res.passed, reason=res.reason, code=res.code.value if res.code else None,
                           max_tracking_error_m=round(res.max_tracking_error, 5))
                if render_dir and res.frames is not None:
                    _write_mp4(Path(render_dir) / f"candidate-{e:05d}.mp4", res.frames, cands.fps)
            row.update(_tactile_verdict(row, state, name, physics, tactile, commanded, scale, sl, tactile_tol,
                                        tac_actions, has_tactile))
            tac_count[row["tactile"]] += 1
            results.append(row)
    finally:
        for rep in replayers.values():
            rep.close()
        for ph in physics.values():
            ph.close()
    passed = sum(r["passed"] for r in results)
    failures: dict[str, int] = {}
    for r in results:
        if not r["passed"]:
            failures[r["code"]] = failures.get(r["code"], 0) + 1
    note = ("the anchors' scenes restored from observation.sim_state" if used["table"] == 0 else
            "the arm and the table alone (no observation.sim_state for the anchors: objects are not replayed)"
            if used["restored"] == 0 else
            f"{used['restored']} restored from observation.sim_state, {used['table']} on the arm and table alone")
    checked = tac_count["consistent"] + tac_count["mismatch"]
    tac_doc = {"version": TACTILE_CHECK_VERSION, "tolerance": tactile_tol, "actions": tac_actions,
               "checked": checked, "mismatched": tac_count["mismatch"], "not_checked": tac_count["not checked"],
               "note": ("every replayed candidate checked against the physics of its restored scene"
                        if checked == len(results) else
                        "did not run: " + _not_checked_why(has_tactile, states, source) if checked == 0 else
                        f"{tac_count['not checked']} of {len(results)} not checked (no restored scene)")}
    return {"dataset": str(Path(cands.root).resolve()), "lineage_id": (cands.lineage or {}).get("id"),
            "replayed": len(results), "passed": passed, "replay_pass_rate": passed / max(1, len(results)),
            "tol_tracking_m": tol_tracking, "scene": note, "failures": failures, "tactile_check": tac_doc,
            "candidates": results}


def _not_checked_why(has_tactile, states, source) -> str:
    if not has_tactile:
        return "the candidates have no observation.tactile"
    if states is None:
        return "no restored scene (no observation.sim_state for the anchors: real robot data cannot be re-simulated)"
    return f"the anchors' dataset {source.root} has no observation.tactile to scale the channels"


def _tactile_verdict(row, state, name, physics, tactile, commanded, scale, sl, tol, tac_actions, has_tactile) -> dict:
    """The candidate's tactile against the physics of its actions (fields for its report row); a
    mismatch fails the candidate when nothing failed it before."""
    if state is None or tactile is None:
        why = "no observation.tactile" if not has_tactile else "no restored scene"
        return {"tactile": "not checked", "tactile_note": why, "tactile_max_error": None}
    ph = physics.setdefault(name, TactilePhysics(name))
    cmd = commanded[sl]
    if not np.isfinite(cmd).all():
        return {"tactile": "not checked", "tactile_note": f"non-finite {tac_actions}", "tactile_max_error": None}
    hit, worst = tactile_mismatch(tactile[sl], ph.run(state, cmd), scale, tol)
    out = {"tactile": "consistent" if hit is None else "mismatch", "tactile_max_error": round(worst, 6)}
    if hit is not None:
        f, c, err = hit
        why = (f"{ReplayCode.TACTILE_MISMATCH.value}: {CHANNELS[c]} at frame {f} is {err:.0%} of its range from "
               f"the replayed physics (tolerance {tol:.0%})")
        out["tactile_note"] = why
        if row["passed"]:
            row.update(passed=False, reason=why, code=ReplayCode.TACTILE_MISMATCH.value)
    return out


def replay_pass(kept, sample: int | None = None, *, seed: int = 0, scene: str | None = None) -> dict:
    """The Replay Pass of a kept set, for summaries: ``{"rate", "n", "passed", "failures"
    (code → count), "scene"}``. A dataset whose instruction is not a simulated task's is replayed
    on the arm and table alone unless ``scene`` names another."""
    from tacodata.sim import TASKS

    if scene is None and any(kept.episode_task(e) not in TASKS.values() for e in range(kept.num_episodes)):
        scene = TABLE
    doc = replay(kept, sample=sample, seed=seed, scene=scene)
    return {"rate": doc["replay_pass_rate"], "n": doc["replayed"], "passed": doc["passed"],
            "failures": doc["failures"], "scene": doc["scene"]}


def _write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    w = VideoWriter(path, fps, frames.shape[2], frames.shape[1], None)
    try:
        w.write(frames)
    finally:
        w.close()

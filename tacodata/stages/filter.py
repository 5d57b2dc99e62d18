"""filter: validity (FR3 kinematics, tactile plausibility), then gain ranking (CONTRACT §4, paper §3.2).

Per candidate j of anchor (τ, t), the checks run in this order and the first failure is the
candidate's ``reason`` (a :class:`Reason`: a :class:`Code`, the frame and the value, rendered as
``"code: detail"``):

1. ``non-finite``: NaN or inf in the tactile, action or progress columns;
2. ``tactile``: a channel outside its calibrated [min, max], each widened to the candidate's own
   frame 0 (the real anchor frame: a candidate is never rejected for a value its anchor has);
3. ``tactile change``: a frame-to-frame change above the channel's ``max_change``;
4. ``tactile spike``: (bounds version 3) a frame whose median-filter residual, less what the
   other channels' residuals predict (the calibrated cross-channel model), exceeds ``max_spike``:
   a contact moves a pad's force and torques together, a sensor spike one channel alone;
5. ``tactile noise``: over a window of ``noise_window`` frames, the median over frames of the
   channels' mean unexplained |residual| / ``max_roughness`` above 1 (white noise is on every
   channel and every frame; contact events on a few);
6. ``tactile frozen``: a value repeated exactly on more frames than any real recording did;
7. ``workspace``: the TCP of the candidate's own ``observation.state`` (FK; when it has one)
   leaves the workspace box, or the commanded TCP leaves it by more than ``command_margin``
   (4 cm: under position control a command leads the arm into what it presses on);
8. ``tcp velocity``, ``tcp acceleration``: the commanded TCP exceeds the FR3's published
   Cartesian limits (3 m/s, 2.5 rad/s; 9 m/s², 17 rad/s²);
9. ``unreachable``: no IK solution continuing from the previous frame's (damped least squares
   with Pinocchio, warm-started, at most ``max_iters`` steps, to 1 mm and 0.01 rad);
10. ``joint position``, ``joint velocity``, ``joint acceleration``: the FR3's published limits,
    with finite differences at the dataset's fps (acceleration over the candidate's own frames;
    the arm's motion before the anchor is not known). A second difference at 10 fps is a
    triangle-weighted mean of the acceleration over ±0.1 s, so it never exceeds the true peak:
    the check is a necessary condition, and the IK's tolerance moves an item's peak by at most
    1.2 rad/s² (measured, docs/filter.md), so it runs on the plain estimate without a tolerance.

Version-2 bounds documents (no ``cross_channel``) check spikes as one-frame excursions that come
back and noise as the median |second difference|; version 1 skips checks 4–6.

The commanded trajectory starts at the TCP pose of the anchor's recorded joint configuration and
integrates the candidate's actions (``delta_ee``: p ← p + Δp, R ← R(Δθ) R, with R(Δθ) the
extrinsic x-y-z Euler rotation in the base frame; ``absolute_ee``: each action is the next pose).
Action s moves the command from frame s to frame s + 1.

Gain g_j = p̂^(j)[H] − p̂[t]. Per anchor, at most K2 valid candidates with g_j ≥ τ_p are kept, the
highest gains first (ties: the lower seed).

Candidates without ``observation.state`` (the vtdit generator makes none) get one in the kept
set: the 7 joint angles of the continuous IK solution of the commanded trajectory, and, when the
anchor's state has a gripper opening (index 7), that opening shifted by the change of the
commanded opening (:func:`gripper_opening`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.dataset.sidecar import rows_to_table
from tacodata.errors import BadParameter, NothingKept, TacoError
from tacodata.runners import LocalRunner
from tacodata.stages.calibrate import noise_statistic, repeat_run, roughness, spikes, unexplained, window_median


class Code(StrEnum):
    """Why a candidate was not kept (the text before the colon of its reason)."""

    NON_FINITE = "non-finite"
    TACTILE = "tactile"
    TACTILE_CHANGE = "tactile change"
    TACTILE_SPIKE = "tactile spike"
    TACTILE_NOISE = "tactile noise"
    TACTILE_FROZEN = "tactile frozen"
    WORKSPACE = "workspace"
    UNREACHABLE = "unreachable"
    JOINT_POSITION = "joint position"
    JOINT_VELOCITY = "joint velocity"
    JOINT_ACCELERATION = "joint acceleration"
    TCP_VELOCITY = "tcp velocity"
    TCP_ACCELERATION = "tcp acceleration"
    RANKED_OUT = "ranked out"


TACTILE_CODES = frozenset({Code.TACTILE, Code.TACTILE_CHANGE, Code.TACTILE_SPIKE, Code.TACTILE_NOISE,
                           Code.TACTILE_FROZEN})
KINEMATIC_CODES = frozenset({Code.WORKSPACE, Code.TCP_VELOCITY, Code.TCP_ACCELERATION, Code.UNREACHABLE,
                             Code.JOINT_POSITION, Code.JOINT_VELOCITY, Code.JOINT_ACCELERATION})


class Reason(str):
    """A verdict's reason: behaves as its text (``"tactile: left.fz = … at frame 3 …"``, what the
    verdicts table stores) and carries ``code``, ``frame`` and ``value`` for code that counts."""

    code: Code
    frame: int | None
    value: float | None

    def __new__(cls, code: Code | str, detail: str, frame: int | None = None, value: float | None = None):
        code = Code(code)
        obj = super().__new__(cls, f"{code.value}: {detail}")
        obj.code, obj.frame, obj.value = code, frame, value
        return obj

    def __reduce__(self):  # pickles (Ray) as itself, not as a plain str
        return (_rebuild_reason, (self.code.value, str(self), self.frame, self.value))

    @property
    def detail(self) -> str:
        return str(self)[len(self.code.value) + 2:]


def _rebuild_reason(code, text, frame, value):
    return Reason(code, text[len(code) + 2:], frame, value)


def reason_code(text: str) -> Code | None:
    """The code of a stored reason text ('' is None); for verdicts read back from parquet."""
    if not text:
        return None
    head = text.split(":")[0]
    try:
        return Code(head)
    except ValueError:
        return None


@dataclass
class FilterStats:
    """What the filter did: candidates, valid, kept, and rejections per reason code."""

    candidates: int
    valid: int
    kept: int
    rejected: dict[Code, int] = field(default_factory=dict)

    @classmethod
    def of(cls, reasons: list[Reason | None], valid: np.ndarray, kept: np.ndarray) -> FilterStats:
        counts: dict[Code, int] = {}
        for r, k in zip(reasons, kept, strict=True):
            if not k and r:
                counts[r.code] = counts.get(r.code, 0) + 1
        return cls(len(reasons), int(np.sum(valid)), int(np.sum(kept)),
                   dict(sorted(counts.items(), key=lambda kv: -kv[1])))

    @property
    def counts(self) -> dict[str, int]:
        return {"candidates": self.candidates, "valid": self.valid, "kept": self.kept}

    @property
    def dropped(self) -> dict[Code, int]:
        return self.rejected

    def shares(self) -> dict[str, float]:
        """Share of all candidates rejected per reason code (``kept`` included)."""
        n = max(1, self.candidates)
        return {"kept": self.kept / n, **{c.value: v / n for c, v in self.rejected.items()}}

    def as_dict(self) -> dict[str, int]:
        """``{"kept": n, "<code>": count, …}`` (JSON-ready)."""
        return {"kept": self.kept, **{c.value: v for c, v in self.rejected.items()}}

    def text(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in self.as_dict().items() if v)


# FR3 reach (m) around the base: a default workspace that only excludes what the arm cannot reach.
DEFAULT_WORKSPACE = ((-0.855, -0.855, -0.36), (0.855, 0.855, 1.19))
# How far (m) a commanded TCP may leave the box: under position control a command leads the arm
# into what it touches (a wipe presses below the board, a jammed peg stops the hand). The replay's
# contact tolerance (replay.TOL_CONTACT) is the same 4 cm.
COMMAND_MARGIN = 0.04


@dataclass(frozen=True)
class Workspace:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @classmethod
    def parse(cls, text: str | None, default=None) -> Workspace:
        if text is None:
            lo, hi = default or DEFAULT_WORKSPACE
            return cls(tuple(map(float, lo)), tuple(map(float, hi)))
        try:
            v = [float(x) for x in text.split(",")]
        except ValueError:
            raise BadParameter("workspace", f"must be xmin,xmax,ymin,ymax,zmin,zmax, got {text!r}") from None
        if len(v) != 6 or not all(np.isfinite(v)) or v[0] >= v[1] or v[2] >= v[3] or v[4] >= v[5]:
            raise BadParameter("workspace", f"must be xmin,xmax,ymin,ymax,zmin,zmax with min < max, got {text!r}")
        return cls((v[0], v[2], v[4]), (v[1], v[3], v[5]))


# ---- commanded trajectory ---------------------------------------------------------------------------
def commanded_poses(start: np.ndarray, actions: np.ndarray, action_space: str = "delta_ee") -> np.ndarray:
    """Commanded TCP poses, (T, 4, 4) for one candidate or (J, T, 4, 4) for a batch: frame 0 is
    ``start`` ((4, 4) or (J, 4, 4)), frame s + 1 follows action s."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(actions, dtype=np.float64)
    single = a.ndim == 2
    if single:
        a, start = a[None], np.asarray(start)[None]
    n_j, n_t = a.shape[:2]
    poses = np.repeat(np.asarray(start, dtype=np.float64)[:, None], n_t, axis=1)
    if n_t >= 2:
        if action_space == "delta_ee":
            steps = Rotation.from_euler("xyz", a[:, :-1, 3:6].reshape(-1, 3)).as_matrix().reshape(n_j, n_t - 1, 3, 3)
            poses[:, 1:, :3, 3] = poses[:, :1, :3, 3] + np.cumsum(a[:, :-1, :3], axis=1)
            rot = poses[:, 0, :3, :3]
            for s in range(n_t - 1):
                rot = steps[:, s] @ rot
                poses[:, s + 1, :3, :3] = rot
        elif action_space == "absolute_ee":
            poses[:, 1:, :3, 3] = a[:, :-1, :3]
            poses[:, 1:, :3, :3] = Rotation.from_euler("xyz", a[:, :-1, 3:6].reshape(-1, 3)).as_matrix().reshape(
                n_j, n_t - 1, 3, 3)
        else:
            raise TacoError(f"action space {action_space!r} is not supported (delta_ee or absolute_ee)")
    return poses[0] if single else poses


# ---- kinematic feasibility ---------------------------------------------------------------------------
@dataclass
class KinematicCheck:
    """FR3 kinematic feasibility of commanded TCP trajectories, with Pinocchio.

    Candidates are checked as a batch, frame by frame: Pinocchio gives each candidate's TCP pose
    and Jacobian (one call), and the damped-least-squares steps of all candidates are solved in
    one batched linear solve. Each frame's IK starts from the previous frame's solution.
    """

    fps: float
    workspace: Workspace = field(default_factory=lambda: Workspace.parse(None))
    tol_pos: float = 1e-3
    tol_rot: float = 1e-2
    max_iters: int = 20
    damping: float = 1e-4
    frame: str = "tcp"
    command_margin: float = COMMAND_MARGIN
    cartesian: bool = True  # the replay turns it off: it executes what the IK solves

    def __post_init__(self):
        import pinocchio as pin

        from tacodata import robot

        self._pin = pin
        self.model = robot.pinocchio_model()
        self.data = self.model.createData()
        self.fid = self.model.getFrameId(self.frame)
        self.q_min, self.q_max = robot.Q_MIN, robot.Q_MAX
        self.dq_max, self.ddq_max = robot.DQ_MAX, robot.DDQ_MAX

    def tcp(self, q: np.ndarray) -> np.ndarray:
        self._pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float)[:7])
        return self.data.oMf[self.fid].homogeneous.copy()

    def _pose_jac(self, qs: np.ndarray, pos: np.ndarray, rot: np.ndarray, jac: np.ndarray, idx: np.ndarray) -> None:
        """Fill TCP position, rotation and Jacobian of the candidates ``idx`` at joint angles ``qs``."""
        pin, model, data, fid = self._pin, self.model, self.data, self.fid
        ref = pin.LOCAL_WORLD_ALIGNED
        for i in idx:
            jac[i] = pin.computeFrameJacobian(model, data, qs[i], fid, ref)  # also updates data.oMf[fid]
            m = data.oMf[fid]
            pos[i] = m.translation
            rot[i] = m.rotation

    def check(self, q0: np.ndarray, actions: np.ndarray, action_space: str = "delta_ee",
              state: np.ndarray | None = None) -> tuple[Reason | None, np.ndarray]:
        """One candidate: (reason or None, joint trajectory (T, 7))."""
        reasons, qs = self.check_batch(np.asarray(q0)[None], np.asarray(actions)[None], action_space,
                                       None if state is None else np.asarray(state)[None])
        return reasons[0], qs[0]

    @staticmethod
    def _outside(reasons: list, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str, note: str = "") -> None:
        """Set the workspace reason of every candidate not rejected yet whose points p (J, T, 3) leave [lo, hi]."""
        out = (p < lo) | (p > hi)
        for j in np.flatnonzero(out.any(axis=(1, 2))):
            if reasons[j] is not None:
                continue
            s, k = np.argwhere(out[j])[0]
            side, bound = ("below", lo[k]) if p[j, s, k] < lo[k] else ("above", hi[k])
            reasons[j] = Reason(Code.WORKSPACE, f"{what} {'xyz'[k]} = {p[j, s, k]:.3f} m at frame {s} is {side} "
                                f"{bound:.3f}{note}", int(s), float(p[j, s, k]))

    def _cartesian(self, reasons: list, poses: np.ndarray) -> None:
        """The FR3's published Cartesian limits on the commanded TCP (translation 3 m/s, 9 m/s²;
        rotation 2.5 rad/s, 17 rad/s²), by differences at the dataset's fps."""
        from scipy.spatial.transform import Rotation

        from tacodata.robot import CARTESIAN_LIMITS as lim

        n_j, n_t = poses.shape[:2]
        if n_t < 2:
            return
        v = np.diff(poses[:, :, :3, 3], axis=1) * self.fps
        rel = poses[:, 1:, :3, :3] @ np.swapaxes(poses[:, :-1, :3, :3], -1, -2)
        w = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(n_j, n_t - 1, 3) * self.fps
        series = [("velocity", "translation", np.linalg.norm(v, axis=-1), lim["translation_velocity"], "m/s", 0),
                  ("velocity", "rotation", np.linalg.norm(w, axis=-1), lim["rotation_velocity"], "rad/s", 0)]
        if n_t > 2:
            series += [("acceleration", "translation", np.linalg.norm(np.diff(v, axis=1), axis=-1) * self.fps,
                        lim["translation_acceleration"], "m/s²", 1),
                       ("acceleration", "rotation", np.linalg.norm(np.diff(w, axis=1), axis=-1) * self.fps,
                        lim["rotation_acceleration"], "rad/s²", 1)]
        for kind, part, values, limit, unit, offset in series:
            bad = values > limit
            for j in np.flatnonzero(bad.any(axis=1)):
                if reasons[j] is not None:
                    continue
                s = int(np.argmax(bad[j]))
                reasons[j] = Reason(Code(f"tcp {kind}"), f"{part} {values[j, s]:.2f} {unit} at frame {s + offset} "
                                    f"exceeds {limit:.2f}", s + offset, float(values[j, s]))

    def check_batch(self, q0: np.ndarray, actions: np.ndarray, action_space: str = "delta_ee",
                    states: np.ndarray | None = None) -> tuple[list[Reason | None], np.ndarray]:
        """Candidates (J, T, 7) from anchor configurations (J, 7): (reasons, joint trajectories (J, T, 7)).
        ``states`` (J, T, ≥ 7): the candidates' own observation.state, when they have one."""
        from scipy.spatial.transform import Rotation

        q0 = np.asarray(q0, dtype=np.float64)[:, :7]
        n_j, n_t = actions.shape[:2]
        start = np.stack([self.tcp(q) for q in q0])
        poses = commanded_poses(start, actions, action_space)
        reasons: list[Reason | None] = [None] * n_j
        lo, hi = np.asarray(self.workspace.lo), np.asarray(self.workspace.hi)
        if states is not None:  # the real kinematic state: FK of observation.state, in the box itself
            st = np.asarray(states, dtype=np.float64)[:, :, :7]
            tcp = np.stack([[self.tcp(q)[:3, 3] for q in traj] for traj in st])
            self._outside(reasons, tcp, lo, hi, "TCP (observation.state)")
        self._outside(reasons, poses[:, :, :3, 3], lo - self.command_margin, hi + self.command_margin,
                      "commanded TCP", f" (the box widened by {self.command_margin:.3f} m)")
        if self.cartesian:
            self._cartesian(reasons, poses)
        active = np.array([r is None for r in reasons])
        qs = np.repeat(q0[:, None], n_t, axis=1)
        q = q0.copy()
        pos, rot, jac = np.zeros((n_j, 3)), np.zeros((n_j, 3, 3)), np.zeros((n_j, 6, 7))
        self._pose_jac(q, pos, rot, jac, np.flatnonzero(active))
        eye = np.eye(6) * self.damping
        for s in range(1, n_t):
            todo = np.flatnonzero(active)
            if not len(todo):
                break
            target_p, target_r = poses[:, s, :3, 3], poses[:, s, :3, :3]
            for _ in range(self.max_iters + 1):
                err = np.concatenate([target_p[todo] - pos[todo],
                                      Rotation.from_matrix(target_r[todo] @ np.swapaxes(rot[todo], 1, 2)).as_rotvec()],
                                     axis=1)
                e_pos = np.linalg.norm(err[:, :3], axis=1)
                done = (e_pos < self.tol_pos) & (np.linalg.norm(err[:, 3:], axis=1) < self.tol_rot)
                todo, err = todo[~done], err[~done]
                if not len(todo):
                    break
                jt = jac[todo]
                step = np.linalg.solve(jt @ np.swapaxes(jt, 1, 2) + eye, err[..., None])
                q[todo] += (np.swapaxes(jt, 1, 2) @ step)[..., 0]
                self._pose_jac(q, pos, rot, jac, todo)
            for j in todo:  # not converged within max_iters
                e = np.linalg.norm(poses[j, s, :3, 3] - pos[j])
                reasons[j] = Reason(Code.UNREACHABLE, f"pose at frame {s} (IK error {e * 1000:.1f} mm)", int(s),
                                    float(e))
                active[j] = False
            qs[active, s] = q[active]
        for j in np.flatnonzero(active):
            reasons[j] = self.limits(qs[j])
        return reasons, qs

    def limits(self, qs: np.ndarray) -> Reason | None:
        """The first FR3 joint limit a joint trajectory (T, 7) violates, or None."""
        for name, values, lo, hi, unit, offset in self._series(qs):
            bad = (values < lo) | (values > hi)
            if bad.any():
                s, j = np.argwhere(bad)[0]
                limit = lo[j] if values[s, j] < lo[j] else hi[j]
                return Reason(Code(f"joint {name}"), f"joint {j + 1} = {values[s, j]:.3f} {unit} at frame "
                              f"{s + offset} exceeds {limit:.3f}", int(s + offset), float(values[s, j]))
        return None

    def _series(self, qs):
        yield "position", qs, self.q_min, self.q_max, "rad", 0
        if len(qs) > 1:
            dq = np.diff(qs, axis=0) * self.fps
            yield "velocity", dq, -self.dq_max, self.dq_max, "rad/s", 1
        if len(qs) > 2:
            ddq = np.diff(qs, n=2, axis=0) * self.fps ** 2
            yield "acceleration", ddq, -self.ddq_max, self.ddq_max, "rad/s²", 1


# ---- tactile plausibility --------------------------------------------------------------------------
def _channel_noise(rough: np.ndarray, bound, names, what: str) -> Reason | None:
    """TACTILE_NOISE for the first channel whose per-channel noise statistic passes its bound."""
    rmax = np.asarray(bound, dtype=np.float64)
    bad = rough > rmax
    if not bad.any():
        return None
    c = int(np.argmax(bad))
    return Reason(Code.TACTILE_NOISE, f"{names[c]} {what}: {rough[c]:.4f} (max {rmax[c]:.4f})", None, float(rough[c]))


def tactile_reason(tactile: np.ndarray, bounds: dict) -> Reason | None:
    """The first tactile check a candidate (T, 12) fails, or None. Frame 0 is the real anchor
    frame: the value bounds are widened to include it."""
    x = np.asarray(tactile, dtype=np.float64)
    names = bounds["channels"]
    lo, hi, dmax = (np.asarray(bounds[k], dtype=np.float64) for k in ("min", "max", "max_change"))
    if len(x):
        lo, hi = np.minimum(lo, x[0]), np.maximum(hi, x[0])
    bad = (x < lo) | (x > hi)
    if bad.any():
        s, c = np.argwhere(bad)[0]
        return Reason(Code.TACTILE, f"{names[c]} = {x[s, c]:.3f} at frame {s} outside [{lo[c]:.3f}, {hi[c]:.3f}]",
                      int(s), float(x[s, c]))
    if len(x) > 1:
        d = np.abs(np.diff(x, axis=0))
        bad = d > dmax
        if bad.any():
            s, c = np.argwhere(bad)[0]
            return Reason(Code.TACTILE_CHANGE, f"{names[c]} changes {d[s, c]:.3f} at frame {s + 1} "
                          f"(max {dmax[c]:.3f})", int(s + 1), float(d[s, c]))
    if "cross_channel" in bounds and len(x) > 2:  # version 3: what the other channels do not explain
        e = unexplained(x, bounds["cross_channel"])
        # frame 1's residual is measured against the real anchor frame: the step from the real
        # motion into the generated one is a change (bounded by max_change), not a sensor spike
        e[0] = 0.0
        if "max_spike" in bounds:
            smax = np.asarray(bounds["max_spike"], dtype=np.float64)
            bad = np.abs(e) > smax
            if bad.any():
                s, c = np.argwhere(bad)[0]
                return Reason(Code.TACTILE_SPIKE, f"{names[c]} jumps {e[s, c]:+.3f} at frame {s + 1} that the other "
                              f"channels do not explain (max {smax[c]:.3f})", int(s + 1), float(e[s, c]))
        if "max_roughness" in bounds and "noise_window" in bounds:
            window = int(bounds["noise_window"])
            stat = noise_statistic(e, bounds["max_roughness"], window)
            if stat > 1:
                return Reason(Code.TACTILE_NOISE, f"the channels' mean unexplained |residual| over {window} frames is "
                              f"{stat:.2f} × its bound (median over the frames)", None, float(stat))
        elif "max_roughness" in bounds:  # the first version-3 documents: a window median per channel
            window = int(bounds.get("roughness_window", 9))
            reason = _channel_noise(window_median(e, window), bounds["max_roughness"], names,
                                    f"median unexplained |residual| over {window} frames")
            if reason is not None:
                return reason
    else:  # version 2 documents: one-frame excursions and second differences per channel
        if "max_spike" in bounds and len(x) > 2:
            sp, smax = spikes(x), np.asarray(bounds["max_spike"], dtype=np.float64)
            bad = sp > smax
            if bad.any():
                s, c = np.argwhere(bad)[0]
                return Reason(Code.TACTILE_SPIKE, f"{names[c]} jumps {sp[s, c]:.3f} and back at frame {s + 1} "
                              f"(max {smax[c]:.3f})", int(s + 1), float(sp[s, c]))
        if "max_roughness" in bounds and len(x) > 2:
            window = int(bounds.get("roughness_window", 9))
            reason = _channel_noise(roughness(x, window), bounds["max_roughness"], names,
                                    f"median |second difference| over {window} frames")
            if reason is not None:
                return reason
    if "max_repeat" in bounds and len(x) > 1:
        runs, allowed = repeat_run(x), np.asarray(bounds["max_repeat"]) + 1
        bad = runs > allowed
        if bad.any():
            c = int(np.argmax(bad))
            same = np.diff(x[:, c]) == 0
            run, start = 0, 0
            for s, v in enumerate(same):
                run = run + 1 if v else 0
                if run > allowed[c]:
                    start = s - run + 1
                    break
            return Reason(Code.TACTILE_FROZEN, f"{names[c]} repeats {x[start, c]:.4f} exactly from frame {start} "
                          f"(real data repeats at most {allowed[c] - 1} times)", int(start), float(x[start, c]))
    return None


def nonfinite_reason(columns: dict[str, np.ndarray]) -> Reason | None:
    for name, values in columns.items():
        v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        bad = ~np.isfinite(v)
        if bad.any():
            s = int(np.argwhere(bad)[0][0])
            return Reason(Code.NON_FINITE, f"{name} at frame {s}", s)
    return None


# ---- selection ----------------------------------------------------------------------------------------
def select(groups: np.ndarray, valid: np.ndarray, gain: np.ndarray, seeds: np.ndarray, *, k2: int,
           tau_p: float) -> np.ndarray:
    """Boolean mask of kept candidates: per group, the ≤ k2 highest-gain valid ones with gain ≥ tau_p."""
    keep = np.zeros(len(valid), dtype=bool)
    ok = valid & (gain >= tau_p)
    for g in np.unique(groups):
        idx = np.flatnonzero((groups == g) & ok)
        order = idx[np.lexsort((seeds[idx], -gain[idx]))]
        keep[order[:k2]] = True
    return keep


# ---- derived state ------------------------------------------------------------------------------------
def gripper_opening(anchor_opening: float, grip: np.ndarray) -> np.ndarray:
    """(T,) gripper opening (m, both fingers) for gripper commands ``grip`` (T,), 1 = closed.

    Frame 0 is the anchor's recorded opening; action s − 1 moves frame s. The opening follows the
    commanded opening 2·FINGER_MAX·(1 − g) by its change since the anchor, clipped to
    [0, 2·FINGER_MAX]: an unchanged command keeps the anchor's opening (an object held at its
    width stays held), opening fully reaches 2·FINGER_MAX, closing with nothing known to stop the
    fingers reaches 0. Position-controlled fingers reach their target within one frame (0.1 s).
    """
    from tacodata.robot import FINGER_MAX

    g = np.clip(np.asarray(grip, dtype=np.float64), 0.0, 1.0)
    w = 2 * FINGER_MAX * (1 - g)
    out = np.empty(len(g))
    out[0] = anchor_opening
    if len(g) > 1:
        out[1:] = np.clip(anchor_opening + (w[:-1] - w[0]), 0.0, 2 * FINGER_MAX)
    return out


def derived_state(qs: np.ndarray, anchor_state: np.ndarray, grip: np.ndarray) -> np.ndarray:
    """observation.state of a candidate without one: (T, D) float32, D = the anchor state's width."""
    a = np.asarray(anchor_state, dtype=np.float64).reshape(-1)
    out = np.zeros((len(qs), max(7, len(a))), dtype=np.float64)
    out[:, :7] = qs
    if len(a) > 7:
        out[:, 7] = gripper_opening(float(a[7]), grip)
        out[:, 8:] = a[8:]
    out[0] = a if len(a) >= 7 else out[0]
    return out.astype(np.float32)


# ---- stage -------------------------------------------------------------------------------------------
def _parent(cands, parent):
    if parent is not None:
        return parent
    p = td.lineage_parent(cands)
    return td.open(p) if p is not None else None


def anchor_states(cands, parent=None) -> np.ndarray:
    """(E, D) anchor ``observation.state`` of every candidate (full width, gripper included)."""
    side = cands.episodes_sidecar
    cols = side.column_names
    if "anchor_state" in cols and side["anchor_state"].null_count == 0:
        return np.array(side["anchor_state"].to_pylist(), dtype=np.float64)
    if "observation.state" in cands.features:
        return cands.column("observation.state")[cands.from_index].astype(np.float64)
    par = _parent(cands, parent)
    if par is None:
        raise TacoError(f"{cands.root}: anchor states are not in the sidecar and the parent dataset is not found "
                        "(pass --parent DIR)")
    return par.column("observation.state")[_parent_rows(cands, par)].astype(np.float64)


def _parent_rows(cands, par) -> np.ndarray:
    cols = cands.episodes_sidecar.column_names
    for c in ("parent_episode", "anchor_frame"):
        if c not in cols:
            raise TacoError(f"{cands.root}: episodes sidecar lacks {c!r}")
    side = cands.episodes_sidecar
    return par.from_index[np.array(side["parent_episode"].to_pylist())] + np.array(side["anchor_frame"].to_pylist())


def anchor_context(cands, parent=None) -> tuple[np.ndarray, np.ndarray]:
    """(q0 (E, 7), p̂[t] (E,)) for every candidate, from the candidates' sidecar
    (``anchor_state``, ``anchor_progress``), else frame 0 / the parent dataset."""
    side = cands.episodes_sidecar
    cols = side.column_names
    q0 = anchor_states(cands, parent)[:, :7]
    p0 = None
    if "anchor_progress" in cols and side["anchor_progress"].null_count == 0:
        p0 = np.array(side["anchor_progress"].to_pylist(), dtype=np.float64)
    if p0 is None:
        par = _parent(cands, parent)
        if par is None:
            raise TacoError(f"{cands.root}: anchor progress is not in the sidecar and the parent dataset is not "
                            "found (pass --parent DIR)")
        if "progress_pred" not in par.features:
            raise TacoError(f"{par.root}: no progress_pred for the anchors' p̂[t]")
        p0 = par.column("progress_pred")[_parent_rows(cands, par)].astype(np.float64)
    assert len(q0) == len(p0) == cands.num_episodes
    return q0, p0


class KinematicWorker:
    """The kinematic check of batches of equal-length candidates, for a runner.

    Built from specs (the candidates' path, the anchors' configurations, fps, the box), so it
    pickles to a Ray actor, whose ``setup()`` opens the dataset and builds the Pinocchio model
    once; a local run passes the dataset it has open.
    """

    def __init__(self, root: str, q0: list, fps: float, workspace: tuple, action_space: str, *,
                 command_margin: float = COMMAND_MARGIN, cands=None):
        self.root, self.q0, self.fps, self.workspace, self.action_space = root, q0, fps, workspace, action_space
        self.command_margin, self.cands = command_margin, cands
        self.checker = self.actions = self.states = None

    def __getstate__(self) -> dict:  # what travels to an actor: the specs, never the open dataset
        return {**self.__dict__, "cands": None, "checker": None, "actions": None, "states": None}

    def setup(self) -> None:
        if self.cands is None:
            self.cands = td.open(self.root)
        self.checker = KinematicCheck(fps=self.fps, workspace=Workspace(*map(tuple, self.workspace)),
                                      command_margin=self.command_margin)
        self.q0 = np.asarray(self.q0, dtype=np.float64)
        self.actions = self.cands.column("action")
        # the candidates' own kinematic state (the sim generator records one; vtdit makes none)
        self.states = self.cands.column("observation.state") if "observation.state" in self.cands.features else None

    def __call__(self, item: dict) -> dict:
        batch = item["episodes"]
        acts = np.stack([self.actions[self.cands.episode_slice(e)] for e in batch])
        states = None
        if self.states is not None and self.states.shape[1] >= 7:
            states = np.stack([self.states[self.cands.episode_slice(e)] for e in batch])
            if not np.isfinite(states[..., :7]).all():
                states = None
        found, qs = self.checker.check_batch(self.q0[batch], acts, self.action_space, states)
        # plain JSON values: a distributed runner sends the record back as JSON
        return {"episodes": batch, "qs": qs.astype(np.float32).tolist(),
                "reasons": [None if r is None else [r.code.value, r.detail, None if r.frame is None else int(r.frame),
                                                    None if r.value is None else float(r.value)] for r in found]}


def filter_candidates(cands, *, out: Path, bounds: dict, k2: int = 8, tau_p: float = 0.0,
                      workspace: Workspace | None = None, parent=None, progress=None, runner=None,
                      command_margin: float = COMMAND_MARGIN) -> tuple[object, FilterStats]:
    """Verdicts for every candidate; a new version with the retained ones (CONTRACT §4) and the
    :class:`FilterStats`. Nothing kept raises :class:`~tacodata.errors.NothingKept` (its
    ``reasons`` counts the rejections per code) and writes nothing."""
    cands.require("observation.tactile", "action", "progress_pred")
    side = cands.episodes_sidecar.to_pylist()
    if any(r["source"] != "imagined" for r in side):
        raise TacoError(f"{cands.root}: filter runs on a candidates dataset (imagined episodes)")
    if k2 < 1:
        raise BadParameter("k2", f"must be at least 1, got {k2}")
    robot = cands.robot or {}
    action_space = robot.get("action_space", "delta_ee")
    if workspace is None:
        ws = robot.get("workspace")
        workspace = Workspace.parse(None, (ws["min"], ws["max"]) if isinstance(ws, dict) else None)
    q0, p0 = anchor_context(cands, parent)
    if not (np.isfinite(command_margin) and command_margin >= 0):
        raise BadParameter("command_margin", f"must be a distance ≥ 0 m, got {command_margin}")
    checker = KinematicCheck(fps=cands.fps, workspace=workspace, command_margin=command_margin)
    tactile, actions, pred = (cands.column(c) for c in ("observation.tactile", "action", "progress_pred"))
    n = cands.num_episodes
    reasons: list[Reason | None] = [None] * n
    gain = np.full(n, np.nan)
    for e in range(n):
        sl = cands.episode_slice(e)
        tac, act, pp = tactile[sl], actions[sl], pred[sl]
        gain[e] = float(pp[-1]) - float(p0[e]) if np.isfinite(pp[-1]) else np.nan
        reasons[e] = (nonfinite_reason({"observation.tactile": tac, "action": act, "progress_pred": pp})
                      or tactile_reason(tac, bounds))
    # Kinematics in batches of equal-length candidates (all of them, for one imagine run), on the runner.
    pending = [e for e in range(n) if reasons[e] is None]
    batches = [[e for e in pending if cands.lengths[e] == length] for length in np.unique(cands.lengths[pending])]
    batches = [b[i:i + 256] for b in batches for i in range(0, len(b), 256)]
    runner = runner or LocalRunner()
    worker = KinematicWorker(str(Path(cands.root).resolve()), q0.tolist(), checker.fps,
                             (checker.workspace.lo, checker.workspace.hi), action_space,
                             command_margin=command_margin, cands=cands if isinstance(runner, LocalRunner) else None)
    results = runner.map(worker, [{"episodes": [int(e) for e in b]} for b in batches])
    joints: dict[int, np.ndarray] = {}
    for rec in (results if progress is None else progress(results, total=len(batches))):
        for e, r, q in zip(rec["episodes"], rec["reasons"], rec["qs"], strict=True):
            reasons[e] = None if r is None else Reason(r[0], r[1], r[2], r[3])
            joints[e] = np.asarray(q, dtype=np.float32)
    valid = np.array([r is None for r in reasons])
    groups = np.array([f"{r.get('parent_episode')}:{r.get('anchor_frame')}" for r in side])
    seeds = np.array([r.get("seed") if r.get("seed") is not None else i for i, r in enumerate(side)])
    kept = select(groups, valid, np.nan_to_num(gain, nan=-np.inf), seeds, k2=k2, tau_p=tau_p)
    for i, r in enumerate(side):
        if valid[i] and not kept[i]:
            reasons[i] = Reason(Code.RANKED_OUT, "gain below τ_p" if gain[i] < tau_p else f"not in the top {k2}",
                                None, float(gain[i]))
        r.update(valid=bool(valid[i]), reason=str(reasons[i] or ""), gain=float(gain[i]))
    stats = FilterStats.of(reasons, valid, kept)
    if not kept.any():
        raise NothingKept(f"{cands.root}: none of {n} candidates was kept ({stats.text()})",
                          {c.value: v for c, v in stats.rejected.items()})
    verdicts = rows_to_table([{**r, "candidate_index": r["episode_index"], "kept": bool(kept[i])}
                              for i, r in enumerate(side)]).drop_columns(["episode_index"])
    kept_idx = np.flatnonzero(kept)
    kept_rows = [{**side[i], "episode_index": j} for j, i in enumerate(kept_idx)]
    params = {"k2": k2, "tau_p": tau_p, "workspace": [workspace.lo, workspace.hi], "command_margin": command_margin,
              "bounds": bounds.get("source"),
              "bounds_version": bounds.get("version", 1), "candidates": n, "kept": int(kept.sum()),
              "rejected": {c.value: v for c, v in stats.rejected.items()}}
    sidecars = {"episodes": rows_to_table(kept_rows), "verdicts": verdicts}
    columns = None
    if "observation.state" not in cands.features:
        anchor = anchor_states(cands, parent)
        columns = {"observation.state": np.concatenate([
            derived_state(joints[int(i)], anchor[i], actions[cands.episode_slice(int(i))][:, 6]) for i in kept_idx])}
        params["derived"] = {"observation.state": (
            "7 joints: the continuous IK solution (Pinocchio, FR3) of the commanded TCP trajectory from the anchor's "
            "state; index 7 (when the anchor has it): the anchor's gripper opening shifted by the change of the "
            "commanded opening 2*0.04*(1-g), clipped to [0, 0.08] m")}
    res = _write(cands, kept_idx, out, params, sidecars, columns, stats)
    return res, stats


def _write(cands, kept_idx: np.ndarray, out: Path, params: dict, sidecars: dict, columns: dict | None,
           stats: FilterStats | None = None):
    """The kept subset as one new version, with the derived columns when there are any."""
    names = None
    if columns is not None:
        width = columns["observation.state"].shape[1]
        names = {"observation.state": [f"fr3_joint{i}" for i in range(1, 8)] + (
            ["gripper_opening"] if width > 7 else []) + [f"state_{i}" for i in range(8, width)]}
    return td.select_episodes(cands, kept_idx.tolist(), out, stage="filter", params=params, sidecars=sidecars,
                              columns=columns, names=names, stage_stats=stats)

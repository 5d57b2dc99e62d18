"""filter: validity (FR3 kinematics, tactile plausibility), then gain ranking (CONTRACT §4, paper §3.2).

Per candidate j of anchor (τ, t), the checks run in this order and the first failure is the
candidate's ``reason`` (with the frame and the value):

1. ``non-finite``: NaN or inf in the tactile, action or progress columns;
2. ``tactile``: a channel outside its calibrated [min, max];
3. ``tactile change``: a frame-to-frame change above the channel's ``max_change``;
4. ``workspace``: the commanded TCP position leaves the workspace box;
5. ``unreachable``: no IK solution continuing from the previous frame's (damped least squares
   with Pinocchio, warm-started, at most ``max_iters`` steps, to 1 mm and 0.01 rad);
6. ``joint position``, ``joint velocity``, ``joint acceleration``: the FR3's published limits,
   with finite differences at the dataset's fps (acceleration over the candidate's own frames;
   the arm's motion before the anchor is not known).

The commanded trajectory starts at the TCP pose of the anchor's recorded joint configuration and
integrates the candidate's actions (``delta_ee``: p ← p + Δp, R ← R(Δθ) R, with R(Δθ) the
extrinsic x-y-z Euler rotation in the base frame; ``absolute_ee``: each action is the next pose).
Action s moves the command from frame s to frame s + 1.

Gain g_j = p̂^(j)[H] − p̂[t]. Per anchor, at most K2 valid candidates with g_j ≥ τ_p are kept, the
highest gains first (ties: the lower seed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tacodata.errors import TacoError

# FR3 reach (m) around the base: a default workspace that only excludes what the arm cannot reach.
DEFAULT_WORKSPACE = ((-0.855, -0.855, -0.36), (0.855, 0.855, 1.19))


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
            raise TacoError(f"--workspace must be xmin,xmax,ymin,ymax,zmin,zmax, got {text!r}") from None
        if len(v) != 6 or not all(np.isfinite(v)) or v[0] >= v[1] or v[2] >= v[3] or v[4] >= v[5]:
            raise TacoError(f"--workspace must be xmin,xmax,ymin,ymax,zmin,zmax with min < max, got {text!r}")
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

    def check(self, q0: np.ndarray, actions: np.ndarray, action_space: str = "delta_ee"
              ) -> tuple[str | None, np.ndarray]:
        """One candidate: (reason or None, joint trajectory (T, 7))."""
        reasons, qs = self.check_batch(np.asarray(q0)[None], np.asarray(actions)[None], action_space)
        return reasons[0], qs[0]

    def check_batch(self, q0: np.ndarray, actions: np.ndarray, action_space: str = "delta_ee"
                    ) -> tuple[list[str | None], np.ndarray]:
        """Candidates (J, T, 7) from anchor configurations (J, 7): (reasons, joint trajectories (J, T, 7))."""
        from scipy.spatial.transform import Rotation

        q0 = np.asarray(q0, dtype=np.float64)[:, :7]
        n_j, n_t = actions.shape[:2]
        start = np.stack([self.tcp(q) for q in q0])
        poses = commanded_poses(start, actions, action_space)
        reasons: list[str | None] = [None] * n_j
        lo, hi = np.asarray(self.workspace.lo), np.asarray(self.workspace.hi)
        p = poses[:, :, :3, 3]
        out = (p < lo) | (p > hi)
        for j in np.flatnonzero(out.any(axis=(1, 2))):
            s, k = np.argwhere(out[j])[0]
            side, bound = ("below", lo[k]) if p[j, s, k] < lo[k] else ("above", hi[k])
            reasons[j] = f"workspace: {'xyz'[k]} = {p[j, s, k]:.3f} m at frame {s} is {side} {bound:.3f}"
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
                reasons[j] = f"unreachable: pose at frame {s} (IK error {e * 1000:.1f} mm)"
                active[j] = False
            qs[active, s] = q[active]
        for j in np.flatnonzero(active):
            reasons[j] = self.limits(qs[j])
        return reasons, qs

    def limits(self, qs: np.ndarray) -> str | None:
        """The first FR3 joint limit a joint trajectory (T, 7) violates, or None."""
        for name, values, lo, hi, unit, offset in self._series(qs):
            bad = (values < lo) | (values > hi)
            if bad.any():
                s, j = np.argwhere(bad)[0]
                limit = lo[j] if values[s, j] < lo[j] else hi[j]
                return (f"joint {name}: joint {j + 1} = {values[s, j]:.3f} {unit} at frame {s + offset} "
                        f"exceeds {limit:.3f}")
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
def tactile_reason(tactile: np.ndarray, bounds: dict) -> str | None:
    """The first frame/channel outside the bounds (value, then change), or None."""
    x = np.asarray(tactile, dtype=np.float64)
    names = bounds["channels"]
    lo, hi, dmax = (np.asarray(bounds[k], dtype=np.float64) for k in ("min", "max", "max_change"))
    bad = (x < lo) | (x > hi)
    if bad.any():
        s, c = np.argwhere(bad)[0]
        return f"tactile: {names[c]} = {x[s, c]:.3f} at frame {s} outside [{lo[c]:.3f}, {hi[c]:.3f}]"
    if len(x) > 1:
        d = np.abs(np.diff(x, axis=0))
        bad = d > dmax
        if bad.any():
            s, c = np.argwhere(bad)[0]
            return f"tactile change: {names[c]} changes {d[s, c]:.3f} at frame {s + 1} (max {dmax[c]:.3f})"
    return None


def nonfinite_reason(columns: dict[str, np.ndarray]) -> str | None:
    for name, values in columns.items():
        v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        bad = ~np.isfinite(v)
        if bad.any():
            return f"non-finite: {name} at frame {int(np.argwhere(bad)[0][0])}"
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


# ---- stage -------------------------------------------------------------------------------------------
def _parent(cands, parent):
    if parent is not None:
        return parent
    import tacodata.dataset as td

    lineage = cands.lineage or {}
    for p in lineage.get("parents", []):
        path = Path(p["path"])
        for cand in (path, Path(cands.root).parent / path.name):
            if (cand / "meta" / "info.json").is_file():
                return td.open(cand)
    return None


def anchor_context(cands, parent=None) -> tuple[np.ndarray, np.ndarray]:
    """(q0 (E, 7), p̂[t] (E,)) for every candidate, from the candidates' sidecar
    (``anchor_state``, ``anchor_progress``), else frame 0 / the parent dataset."""
    side = cands.episodes_sidecar
    n = cands.num_episodes
    cols = side.column_names
    q0 = p0 = None
    if "anchor_state" in cols and side["anchor_state"].null_count == 0:
        q0 = np.array(side["anchor_state"].to_pylist(), dtype=np.float64)[:, :7]
    if "anchor_progress" in cols and side["anchor_progress"].null_count == 0:
        p0 = np.array(side["anchor_progress"].to_pylist(), dtype=np.float64)
    if q0 is None and "observation.state" in cands.features:
        q0 = cands.column("observation.state")[cands.from_index][:, :7].astype(np.float64)
    if q0 is None or p0 is None:
        par = _parent(cands, parent)
        if par is None:
            raise TacoError(f"{cands.root}: anchor states/progress are not in the sidecar and the parent dataset "
                            "is not found (pass --parent DIR)")
        for c in ("parent_episode", "anchor_frame"):
            if c not in cols:
                raise TacoError(f"{cands.root}: episodes sidecar lacks {c!r}")
        rows = par.from_index[np.array(side["parent_episode"].to_pylist())] + np.array(side["anchor_frame"].to_pylist())
        if q0 is None:
            q0 = par.column("observation.state")[rows][:, :7].astype(np.float64)
        if p0 is None:
            if "progress_pred" not in par.features:
                raise TacoError(f"{par.root}: no progress_pred for the anchors' p̂[t]")
            p0 = par.column("progress_pred")[rows].astype(np.float64)
    assert len(q0) == len(p0) == n
    return q0, p0


class _KinematicWorker:
    def __init__(self, cands, q0: np.ndarray, checker: KinematicCheck, action_space: str):
        self.cands, self.q0, self.checker, self.action_space = cands, np.asarray(q0), checker, action_space
        self.actions = cands.column("action")

    def __call__(self, item: dict) -> dict:
        batch = item["episodes"]
        acts = np.stack([self.actions[self.cands.episode_slice(e)] for e in batch])
        found, _ = self.checker.check_batch(self.q0[batch], acts, self.action_space)
        return {"episodes": batch, "reasons": found}


class _KinematicFactory:
    """Builds a kinematic worker inside a Ray actor (Pinocchio model set up once per actor)."""

    def __init__(self, root: str, q0: list, fps: float, workspace: tuple, action_space: str):
        self.root, self.q0, self.fps, self.workspace, self.action_space = root, q0, fps, workspace, action_space

    def __call__(self) -> _KinematicWorker:
        import tacodata.dataset as td

        chk = KinematicCheck(fps=self.fps, workspace=Workspace(tuple(self.workspace[0]), tuple(self.workspace[1])))
        return _KinematicWorker(td.open(self.root), np.asarray(self.q0), chk, self.action_space)


def filter_candidates(cands, *, out: Path, bounds: dict, k2: int = 8, tau_p: float = 0.0,
                      workspace: Workspace | None = None, parent=None, progress=None, runner=None):
    """Verdicts for every candidate; a new version with the retained ones (CONTRACT §4)."""
    import tacodata.dataset as td
    from tacodata.dataset.sidecar import rows_to_table

    cands.require("observation.tactile", "action", "progress_pred")
    side = cands.episodes_sidecar.to_pylist()
    if any(r["source"] != "imagined" for r in side):
        raise TacoError(f"{cands.root}: filter runs on a candidates dataset (imagined episodes)")
    if k2 < 1:
        raise TacoError(f"--k2 must be at least 1, got {k2}")
    robot = cands.robot or {}
    action_space = robot.get("action_space", "delta_ee")
    if workspace is None:
        ws = robot.get("workspace")
        workspace = Workspace.parse(None, (ws["min"], ws["max"]) if isinstance(ws, dict) else None)
    q0, p0 = anchor_context(cands, parent)
    checker = KinematicCheck(fps=cands.fps, workspace=workspace)
    tactile, actions, pred = (cands.column(c) for c in ("observation.tactile", "action", "progress_pred"))
    n = cands.num_episodes
    reasons: list[str] = [""] * n
    gain = np.full(n, np.nan)
    for e in range(n):
        sl = cands.episode_slice(e)
        tac, act, pp = tactile[sl], actions[sl], pred[sl]
        gain[e] = float(pp[-1]) - float(p0[e]) if np.isfinite(pp[-1]) else np.nan
        reasons[e] = (nonfinite_reason({"observation.tactile": tac, "action": act, "progress_pred": pp})
                      or tactile_reason(tac, bounds) or "")
    # Kinematics in batches of equal-length candidates (all of them, for one imagine run), on the runner.
    pending = [e for e in range(n) if not reasons[e]]
    batches = [[e for e in pending if cands.lengths[e] == length] for length in np.unique(cands.lengths[pending])]
    batches = [b[i:i + 256] for b in batches for i in range(0, len(b), 256)]
    from tacodata.runners import LocalRunner

    runner = runner or LocalRunner()
    if isinstance(runner, LocalRunner):
        def factory():
            return _KinematicWorker(cands, q0, checker, action_space)
    else:
        factory = _KinematicFactory(str(Path(cands.root).resolve()), q0.tolist(), checker.fps,
                                    (checker.workspace.lo, checker.workspace.hi), action_space)
    results = runner.map(factory, [{"episodes": [int(e) for e in b]} for b in batches])
    for rec in (results if progress is None else progress(results, total=len(batches))):
        for e, r in zip(rec["episodes"], rec["reasons"], strict=True):
            reasons[e] = r or ""
    valid = np.array([r == "" for r in reasons])
    groups = np.array([f"{r.get('parent_episode')}:{r.get('anchor_frame')}" for r in side])
    seeds = np.array([r.get("seed") if r.get("seed") is not None else i for i, r in enumerate(side)])
    kept = select(groups, valid, np.nan_to_num(gain, nan=-np.inf), seeds, k2=k2, tau_p=tau_p)
    for i, r in enumerate(side):
        if valid[i] and not kept[i]:
            reasons[i] = "ranked out: gain below τ_p" if gain[i] < tau_p else f"ranked out: not in the top {k2}"
        r.update(valid=bool(valid[i]), reason=reasons[i], gain=float(gain[i]))
    verdicts = rows_to_table([{**r, "candidate_index": r["episode_index"], "kept": bool(kept[i])}
                              for i, r in enumerate(side)]).drop_columns(["episode_index"])
    summary = summarize(reasons, kept)
    if not kept.any():
        raise TacoError(f"{cands.root}: none of {n} candidates was kept ({summary_text(summary)})")
    kept_idx = np.flatnonzero(kept)
    kept_rows = [{**side[i], "episode_index": j} for j, i in enumerate(kept_idx)]
    params = {"k2": k2, "tau_p": tau_p, "workspace": [workspace.lo, workspace.hi], "bounds": bounds.get("source"),
              "candidates": n, "kept": int(kept.sum())}
    res = td.select_episodes(cands, kept_idx.tolist(), out, stage="filter", params=params,
                             sidecars={"episodes": rows_to_table(kept_rows), "verdicts": verdicts})
    return res, summary


def summarize(reasons: list[str], kept: np.ndarray) -> dict[str, int]:
    """Counts per reason kind (the text before the first colon), plus ``kept``."""
    out: dict[str, int] = {"kept": int(np.sum(kept))}
    for r, k in zip(reasons, kept, strict=True):
        if k:
            continue
        kind = r.split(":")[0] if r else "valid"
        out[kind] = out.get(kind, 0) + 1
    return out


def summary_text(summary: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in summary.items() if v)

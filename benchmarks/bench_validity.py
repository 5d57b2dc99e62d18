"""The validity checks as classifiers: false rejects on ground truth, detection of corruptions.

For each simulated task, on fresh simulator seeds (a calibration dataset with one seed, an
evaluation dataset with another):

- ground truth (every segment is physics, made by MuJoCo):
  - ``sim segments``: the ``sim`` generator's candidates (the anchor's physics state restored, the
    scripted expert with seeded perturbations), anchored in failed rollouts around their onset,
    with the commands the simulator executed as actions;
  - ``rollouts before onset``: windows of held-out rollouts that end before the failure onset
    (any window of a successful one), with their recorded actions;
  - ``demos``: held-out demonstrations, whole, replayed from their first frame;
- corrupted copies of the sim segments (frame 0, the real anchor frame, is never corrupted):
  - tactile: ``noise`` (white, σ = 10% of each channel's calibration range), ``spike`` (one frame
    of one channel moved by 50% of its range), ``frozen`` (every channel held from a random
    frame on), ``swapped fingers`` (left and right pads exchanged), ``sign flip`` (all channels
    negated), ``time reversal`` (frames 1..H reversed);
  - kinematic: ``teleport`` (one action jumps 0.15 m sideways), ``joint-limit excursion``
    (0.35 rad per frame about the TCP's approach axis, about 4 rad in all), ``into the table``
    (3 cm down per frame), ``3x speed`` (every motion increment tripled), ``unreachable pose``
    (one action commands a pose 1.2 m further out, past the FR3's 0.855 m reach).

Each row says how many items one check rejects: ``tactile`` (the filter's tactile checks with the
calibrated bounds), ``kinematic`` (the filter's workspace, IK and joint-limit checks),
``replay`` (the MuJoCo replay of the joint trajectory in the anchor's restored scene),
``physics`` (the replay's tactile consistency check: the pads' wrench the simulator's controller
produces for the item's actions from the anchor's state, against its tactile), ``filter``
(tactile or kinematic) and ``any``. Calibration variants are compared on the tactile checks; the
physics check's tolerance is swept, and ``physics_sensitivity`` measures what it is robust to.

    uv run python benchmarks/bench_validity.py --out /tmp/validity --tasks insert --results benchmarks
    uv run python benchmarks/bench_validity.py --out /tmp/validity --tasks wipe_whiteboard --results benchmarks \
        --markdown benchmarks/RESULTS-validity.md

(datasets and sim segments are cached in --out; ``--only-markdown`` rebuilds the tables.)
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path

import numpy as np

TACTILE_CORRUPTIONS = ("noise", "spike", "frozen", "swapped fingers", "sign flip", "time reversal")
KINEMATIC_CORRUPTIONS = ("teleport", "joint-limit excursion", "into the table", "3x speed", "unreachable pose")


# ---- corruptions (frame 0 is the real anchor frame and stays) ------------------------------------------
def corrupt_tactile(tactile: np.ndarray, kind: str, rng: np.random.Generator, scale: np.ndarray) -> np.ndarray:
    """A corrupted copy of a (T, 12) tactile segment; ``scale`` (12,) is each channel's real range."""
    x = np.array(tactile, dtype=np.float32)
    n = len(x)
    if kind == "noise":
        x[1:] += (rng.normal(0, 1, (n - 1, 12)) * 0.1 * scale).astype(np.float32)
    elif kind == "spike":
        f, c = int(rng.integers(1, n - 1)), int(rng.integers(0, 12))
        x[f, c] += np.float32(rng.choice([-1, 1]) * 0.5 * scale[c])
    elif kind == "frozen":
        f = int(rng.integers(1, n - 3))
        x[f:] = x[f]
    elif kind == "swapped fingers":
        x[1:] = np.concatenate([x[1:, 6:], x[1:, :6]], axis=1)
    elif kind == "sign flip":
        x[1:] = -x[1:]
    elif kind == "time reversal":
        x[1:] = x[1:][::-1]
    else:
        raise ValueError(kind)
    return x


def corrupt_actions(actions: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """A corrupted copy of (T, 7) delta-EE actions (action s moves frame s to s + 1)."""
    a = np.array(actions, dtype=np.float64)
    n = len(a)
    if kind == "teleport":
        f, ang = int(rng.integers(0, n - 1)), rng.uniform(0, 2 * np.pi)
        a[f, :2] += 0.15 * np.array([np.cos(ang), np.sin(ang)])
    elif kind == "joint-limit excursion":
        a[:-1, 5] += 0.35 * np.sign(rng.normal())  # about base z, which the downward TCP's approach axis is
    elif kind == "into the table":
        a[:-1, 2] -= 0.03
    elif kind == "3x speed":
        a[:, :6] *= 3.0
    elif kind == "unreachable pose":
        f = int(rng.integers(0, n - 1))
        a[f, 0] += 1.2
    else:
        raise ValueError(kind)
    return a.astype(np.float32)


# ---- data ---------------------------------------------------------------------------------------------
def sim_segments(ds, *, horizon: int, per_anchor: int, seed: int) -> list[dict]:
    """The sim generator's segments anchored in the failed rollouts of ``ds`` (onset − 8 … onset + 2)."""
    from tacodata.backends import Anchor
    from tacodata.backends.sim import SimGenerator

    gen = SimGenerator()
    tac, state, sim = (ds.column(c) for c in ("observation.tactile", "observation.state", "observation.sim_state"))
    out = []
    try:
        for r in ds.episodes_sidecar.to_pylist():
            if r["outcome"] != "failure":
                continue
            e, onset = r["episode_index"], r["failure_onset"]
            for t in range(max(1, onset - 8), min(onset + 3, int(ds.lengths[e]) - 1), 2):
                row = ds.from_index[e] + t
                anchor = Anchor(episode=e, frame=t, task=ds.episode_task(e), image=np.zeros((32, 32, 3), np.uint8),
                                tactile=tac[row], state=state[row], sim_state=sim[row])
                seeds = [int(s) for s in np.random.SeedSequence([seed, e, t]).generate_state(per_anchor)]
                for seg in gen.sample(anchor, seeds, horizon):
                    x = seg.tactile.copy()
                    x[0] = tac[row]  # imagine puts the real anchor frame first
                    out.append({"kind": "sim segments", "task": ds.episode_task(e), "tactile": x,
                                "action": seg.extra["action.commanded"], "q0": state[row].astype(np.float64),
                                "state": seg.state.astype(np.float64), "sim_state": sim[row]})
    finally:
        gen.close()
    return out


def real_windows(ds, *, horizon: int, source: str = "rollout", step: int = 3) -> list[dict]:
    """Windows of T = horizon + 1 frames of the ``source`` episodes of ``ds`` (rollouts: ending before
    their onset; demos: anywhere)."""
    tac, state, act, sim = (ds.column(c) for c in ("observation.tactile", "observation.state", "action",
                                                    "observation.sim_state"))
    kind = "rollouts before onset" if source == "rollout" else "demos"
    out = []
    for r in ds.episodes_sidecar.to_pylist():
        if r["source"] != source:
            continue
        e, n = r["episode_index"], int(ds.lengths[r["episode_index"]])
        end = r["failure_onset"] if r["outcome"] == "failure" else n
        for t in range(0, end - horizon, step):
            sl = slice(ds.from_index[e] + t, ds.from_index[e] + t + horizon + 1)
            it = {"kind": kind, "task": ds.episode_task(e), "tactile": tac[sl], "action": act[sl],
                  "q0": state[sl][0].astype(np.float64), "sim_state": sim[sl][0]}
            if source == "rollout":
                it["state"] = state[sl].astype(np.float64)
            out.append(it)
    return out


def demos(ds) -> list[dict]:
    tac, state, act, sim = (ds.column(c) for c in ("observation.tactile", "observation.state", "action",
                                                    "observation.sim_state"))
    out = []
    for r in ds.episodes_sidecar.to_pylist():
        if r["source"] == "demo":
            sl = ds.episode_slice(r["episode_index"])
            out.append({"kind": "demos", "task": ds.episode_task(r["episode_index"]), "tactile": tac[sl],
                        "action": act[sl], "q0": state[sl][0].astype(np.float64),
                        "state": state[sl].astype(np.float64), "sim_state": sim[sl][0]})
    return out


# ---- checks ---------------------------------------------------------------------------------------------
class Checks:
    """The filter's tactile and kinematic checks and the replay, on single items."""

    def __init__(self, task: str, bounds: dict, workspace, command_margin: float | None = None,
                 use_state: bool = True):
        from tacodata.stages.filter import COMMAND_MARGIN, KinematicCheck, Workspace

        self.task, self.bounds, self.use_state = task, bounds, use_state
        box = Workspace(tuple(workspace[0]), tuple(workspace[1]))
        margin = COMMAND_MARGIN if command_margin is None else command_margin
        self.kin = KinematicCheck(fps=10, workspace=box, command_margin=margin)
        # the replay's own IK (no box, no Cartesian limits: it executes what the IK solves)
        self.ik = KinematicCheck(fps=10, workspace=Workspace.parse("-10,10,-10,10,-10,10"), command_margin=0.0,
                                 cartesian=False)
        self._replayer = None
        self._physics = None
        self._phys_cache: dict = {}
        self.scale = None  # (12,) channel ranges of the anchors' dataset, as the replay takes them
        self.tactile_tol = None

    def physics_error(self, item) -> float:
        """The largest difference (share of the channel's range) between the item's tactile and the
        simulator's wrench for its actions, frames 1 … T − 1."""
        from tacodata.stages.replay import TactilePhysics, tactile_mismatch

        if self._physics is None:
            self._physics = TactilePhysics(self.task)
        key = id(item["action"])
        hit = self._phys_cache.get(key)
        if hit is None or hit[0] is not item["action"]:
            hit = self._phys_cache[key] = (item["action"], self._physics.run(item["sim_state"], item["action"]))
        return tactile_mismatch(item["tactile"], hit[1], self.scale, 1.0)[1]

    def physics(self, item):
        from tacodata.stages.replay import TACTILE_TOL

        err = self.physics_error(item)
        tol = TACTILE_TOL if self.tactile_tol is None else self.tactile_tol
        return None if err <= tol else f"tactile mismatch ({err:.0%} of a range)"

    def tactile(self, item, bounds=None):
        from tacodata.stages.filter import tactile_reason

        return tactile_reason(item["tactile"], bounds or self.bounds)

    def kinematic(self, item):
        state = item.get("state") if self.use_state else None
        reason, _ = self.kin.check(item["q0"][:7], item["action"], state=state)
        return reason

    def replay(self, item):
        from tacodata.stages.filter import commanded_poses
        from tacodata.stages.replay import Replayer

        if self._replayer is None:
            self._replayer = Replayer(self.task, fps=10, sim_state=item["sim_state"])
        reason, qs = self.ik.check(item["q0"][:7], item["action"])
        if reason is not None and not reason.code.value.startswith("joint"):
            return f"no joint trajectory ({reason})"
        tcp = commanded_poses(self.ik.tcp(item["q0"][:7]), item["action"])[:, :3, 3]
        res = self._replayer.run(qs, tcp, np.asarray(item["action"])[:, 6], sim_state=item["sim_state"])
        return None if res.passed else res.reason

    def close(self):
        if self._replayer is not None:
            self._replayer.close()
        if self._physics is not None:
            self._physics.close()


def head(reason) -> str | None:
    return None if reason is None else str(reason).split(":")[0].split(" (")[0]


def evaluate(items: list[dict], checks: Checks, which: tuple[str, ...]) -> dict:
    rows = {w: Counter() for w in which}
    for it in items:
        for w in which:
            rows[w][head(getattr(checks, w)(it))] += 1
    n = len(items)
    return {"n": n, **{w: {"rejected": n - c[None], "reasons": {k: v for k, v in c.items() if k}}
                       for w, c in rows.items()}}


# ---- tactile–motion consistency models that were tried and not adopted (docs/filter.md) -------------------
def consistency_study(cal, truth: dict, segs: list[dict], horizon: int) -> dict:
    """Three models of the tactile signal fitted on the calibration data, each with a threshold at
    1.5 × its largest score over the calibration data's own windows: share of ground truth rejected
    and of swapped-finger / time-reversed copies caught.

    - ``dynamics``: F[t] from F[t−1] and the action a[t−1] (ridge least squares); score: a segment's
      mean squared residual (per channel over its 90th-percentile residual) from frame 2 on;
    - ``left-right``: the right pad's six channels from the left pad's (least squares); score: the
      median over frames of the squared residual over the residual's standard deviation;
    - ``anchor seam``: the Mahalanobis distance of F[1] − F[0] among the real one-frame changes.
    """
    x_all, a_all = cal.column("observation.tactile").astype(np.float64), cal.column("action").astype(np.float64)
    eps = [(x_all[cal.episode_slice(e)], a_all[cal.episode_slice(e)]) for e in range(cal.num_episodes)]
    wins = [(x[i:i + horizon + 1], a[i:i + horizon + 1]) for x, a in eps for i in range(0, len(x) - horizon, 2)]

    def dyn_feats(x, a):
        return np.concatenate([x[:-1], a[:-1], np.ones((len(x) - 1, 1))], 1), x[1:]

    f = np.concatenate([dyn_feats(x, a)[0] for x, a in eps])
    y = np.concatenate([dyn_feats(x, a)[1] for x, a in eps])
    mu, sd = f.mean(0), f.std(0) + 1e-9
    mu[-1], sd[-1] = 0.0, 1.0
    fn = (f - mu) / sd
    w = np.linalg.solve(fn.T @ fn + 1e-3 * len(f) * np.eye(f.shape[1]), fn.T @ y)
    s_dyn = np.quantile(np.abs(y - fn @ w), 0.9, axis=0) + 1e-6

    def dyn(x, a):
        fx, yx = dyn_feats(np.asarray(x, np.float64), np.asarray(a, np.float64))
        return float(((((yx - ((fx - mu) / sd) @ w) / s_dyn)[1:]) ** 2).mean())

    left = np.c_[x_all[:, :6], np.ones(len(x_all))]
    lr_w = np.linalg.lstsq(left, x_all[:, 6:], rcond=None)[0]
    lr_s = (x_all[:, 6:] - left @ lr_w).std(0) + 1e-6

    def lr(x, a):
        x = np.asarray(x, np.float64)
        return float(np.median((((x[:, 6:] - np.c_[x[:, :6], np.ones(len(x))] @ lr_w) / lr_s) ** 2).sum(1)))

    d = np.concatenate([np.diff(x, axis=0) for x, _ in eps])
    d_s = np.quantile(np.abs(d), 0.99, axis=0) + 1e-3
    d_ci = np.linalg.inv(np.cov((d / d_s).T) + 1e-3 * np.eye(12))

    def seam(x, a):
        v = (np.asarray(x[1], np.float64) - np.asarray(x[0], np.float64)) / d_s
        return float(v @ d_ci @ v)

    copies = {k: [{**it, "tactile": corrupt_tactile(it["tactile"], k, np.random.default_rng(0), None)} for it in segs]
              for k in ("swapped fingers", "time reversal")}
    out = {}
    for name, score in (("dynamics", dyn), ("left-right", lr), ("anchor seam", seam)):
        thr = 1.5 * max(score(x, a) for x, a in wins)
        row = {}
        for k, items in [*truth.items(), *copies.items()]:
            row[k] = sum(score(it["tactile"], it["action"]) > thr for it in items) / max(1, len(items))
        out[name] = row
    return out


def physics_sensitivity(task: str, cal, checks: Checks, horizon: int, every: int = 6) -> dict:
    """What the physics check holds against: on every ``every``-th window of the calibration data's
    real episodes (demos and rollouts before onset), the largest difference (share of range)
    between the recorded tactile and the wrench of (a) the same actions through the simulator's
    controller (the check), (b) the same commands with N(0, σ) per frame added to the position
    increments, σ = 0.1 and 1 mm, (c) the replay's joint trajectory (the filter's IK, tracked by
    the joints: another executor of the same commanded motion)."""
    from tacodata.stages.filter import commanded_poses
    from tacodata.stages.replay import Replayer, TactilePhysics, tactile_mismatch

    items = (real_windows(cal, horizon=horizon) + real_windows(cal, horizon=horizon, source="demo"))[::every]
    ph, rep = TactilePhysics(task), None
    rng = np.random.default_rng(0)
    errs: dict[str, list] = {"controller (the check)": [], "commands + 0.1 mm noise": [],
                             "commands + 1 mm noise": [], "joint-trajectory replay": []}
    try:
        for it in items:
            a = np.asarray(it["action"], np.float64)
            for name, sig in (("controller (the check)", 0.0), ("commands + 0.1 mm noise", 1e-4),
                              ("commands + 1 mm noise", 1e-3)):
                b = a.copy()
                b[:, :3] += rng.normal(0, sig, (len(b), 3)) if sig else 0.0
                errs[name].append(tactile_mismatch(it["tactile"], ph.run(it["sim_state"], b), checks.scale, 1.0)[1])
            rep = rep or Replayer(task, fps=10, sim_state=it["sim_state"])
            reason, qs = checks.ik.check(it["q0"][:7], it["action"])
            if reason is None or reason.code.value.startswith("joint"):
                tcp = commanded_poses(checks.ik.tcp(it["q0"][:7]), it["action"])[:, :3, 3]
                res = rep.run(qs, tcp, a[:, 6], sim_state=it["sim_state"], tactile=True)
                if res.passed:
                    errs["joint-trajectory replay"].append(
                        tactile_mismatch(it["tactile"], res.tactile, checks.scale, 1.0)[1])
    finally:
        ph.close()
        if rep is not None:
            rep.close()
    return {k: {"n": len(v), "p50": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(max(v))}
            for k, v in errs.items() if v}


TOLERANCES = (0.001, 0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7)


def acceleration_study(truth: dict, box) -> dict:
    """How much of the joint-acceleration estimate is the IK's tolerance: per ground-truth kind, the
    95th percentile and the maximum over items of the peak |second difference| × fps² of the IK
    solution (default tolerance 1 mm / 0.01 rad, and tenfold tighter) and of the recorded
    ``observation.state``; and the largest change of an item's peak between the two tolerances."""
    from tacodata.stages.filter import KinematicCheck, Workspace

    ws = Workspace(tuple(box[0]), tuple(box[1]))
    chk = {"default": KinematicCheck(fps=10, workspace=ws, cartesian=False),
           "tight": KinematicCheck(fps=10, workspace=ws, cartesian=False, tol_pos=1e-4, tol_rot=1e-3)}

    def peak(q):
        return float(np.abs(np.diff(np.asarray(q)[:, :7], n=2, axis=0)).max() * 100) if len(q) > 2 else 0.0

    out = {}
    for name, items in truth.items():
        peaks = {k: np.array([peak(c.check(it["q0"][:7], it["action"])[1]) for it in items]) for k, c in chk.items()}
        peaks["recorded state"] = np.array([peak(it["state"]) for it in items])
        out[name] = {**{k: {"p95": float(np.percentile(v, 95)), "max": float(v.max()),
                            "over 10": int((v > 10).sum())} for k, v in peaks.items()},
                     "largest change with the tolerance": float(np.abs(peaks["default"] - peaks["tight"]).max()),
                     "n": len(items)}
    return out


def _cached(path: Path, make):
    """``make()``, pickled at ``path`` and read back on the next run (segments take minutes on 2 cores)."""
    import pickle

    if path.exists():
        return pickle.loads(path.read_bytes())
    value = make()
    path.write_bytes(pickle.dumps(value))
    return value


def run_task(task: str, args) -> dict:
    import tacodata.dataset as td
    from tacodata.sim import generate
    from tacodata.sim.record import ROBOT_JSON
    from tacodata.stages.calibrate import calibrate

    out = Path(args.out)
    t0 = time.perf_counter()
    cal_path, ev_path = out / f"{task}-cal-{args.seed_cal}", out / f"{task}-eval-{args.seed_eval}"
    cal = td.open(cal_path) if cal_path.exists() else generate(
        task, cal_path, demos=args.demos, rollouts=args.rollouts, seed=args.seed_cal, size=32, progress=False)
    ev = td.open(ev_path) if ev_path.exists() else generate(
        task, ev_path, demos=args.eval_demos, rollouts=args.eval_rollouts, seed=args.seed_eval, size=32, progress=False)
    variants = {"demos only (old default)": calibrate(cal, sources=("demo",), failures="exclude", margin=0.25),
                "demos + rollouts before onset": calibrate(cal, failures="before-onset", margin=args.margin),
                "all real episodes, no spike floor": calibrate(cal, margin=args.margin, spike_share=0.0),
                "all real episodes, residual margin 1.5": calibrate(cal, margin=args.margin, residual_margin=1.5),
                "all real episodes, residual margin 2.5": calibrate(cal, margin=args.margin, residual_margin=2.5),
                "all real episodes (default)": calibrate(cal, margin=args.margin)}
    bounds = variants["all real episodes (default)"]
    x = cal.column("observation.tactile").astype(np.float64)
    scale = np.quantile(x, 0.999, axis=0) - np.quantile(x, 0.001, axis=0)
    ws = ROBOT_JSON["workspace"]
    box = (ws["min"], ws["max"])
    checks = Checks(task, bounds, box)
    from tacodata.stages.replay import TACTILE_TOL, calibrate_tactile, tactile_scale

    checks.scale = tactile_scale(ev)  # the replay scales by the anchors' dataset
    segs = _cached(out / f"{task}-segs-{args.seed_eval}-h{args.horizon}-k{args.per_anchor}.pkl",
                   lambda: sim_segments(ev, horizon=args.horizon, per_anchor=args.per_anchor, seed=args.seed_eval))
    truth = {"sim segments": segs, "rollouts before onset": real_windows(ev, horizon=args.horizon),
             "demos": demos(ev)}
    t_data = time.perf_counter() - t0
    res = {"task": task, "ground truth": {}, "corruptions": {}, "calibration variants": {}, "workspace variants": {}}
    try:
        sweep = res["physics tolerance sweep"] = {}
        for name, items in truth.items():
            res["ground truth"][name] = evaluate(items, checks, ("tactile", "kinematic", "replay", "physics"))
            filt = sum(1 for it in items if checks.tactile(it) is not None or checks.kinematic(it) is not None)
            res["ground truth"][name]["filter"] = {"rejected": filt}
            res["ground truth"][name]["replay with physics"] = {
                "rejected": sum(1 for it in items if checks.replay(it) is not None or checks.physics(it) is not None)}
            res["ground truth"][name]["any"] = {"rejected": sum(1 for it in items if any(
                getattr(checks, w)(it) is not None for w in ("tactile", "kinematic", "replay", "physics")))}
            errs = np.array([checks.physics_error(it) for it in items])
            sweep[name] = {str(t): float((errs > t).mean()) for t in TOLERANCES}
            sweep[name]["largest error"] = float(errs.max())
        for vname, b in variants.items():
            res["calibration variants"][vname] = {
                name: sum(checks.tactile(it, b) is not None for it in items) / max(1, len(items))
                for name, items in truth.items()}
        rng = np.random.default_rng(args.seed_eval)
        for kind in TACTILE_CORRUPTIONS:
            items = []
            noop = 0
            for s in segs:
                c = corrupt_tactile(s["tactile"], kind, rng, scale)
                if np.abs(c.astype(np.float64) - s["tactile"]).max() < 0.05:  # nothing changed above the floor
                    noop += 1
                    continue
                items.append({**s, "tactile": c})
            res["corruptions"][kind] = {**evaluate(items, checks, ("tactile", "physics")), "unchanged": noop}
            res["corruptions"][kind]["tactile or physics"] = {
                "rejected": sum(1 for it in items if checks.tactile(it) is not None or checks.physics(it) is not None)}
            errs = np.array([checks.physics_error(it) for it in items])
            sweep[kind] = {str(t): float((errs > t).mean()) for t in TOLERANCES}
            sweep[kind]["smallest error"] = float(errs.min())
            for vname, b in variants.items():
                res["calibration variants"][vname][kind] = (
                    sum(checks.tactile(it, b) is not None for it in items) / max(1, len(items)))
        corrupted = {}
        for kind in KINEMATIC_CORRUPTIONS:
            items = corrupted[kind] = [{**s, "action": corrupt_actions(s["action"], kind, rng)} for s in segs]
            r = evaluate(items, checks, ("kinematic", "replay", "physics"))
            r["any"] = {"rejected": sum(1 for it in items if checks.kinematic(it) is not None
                                        or checks.replay(it) is not None)}
            res["corruptions"][kind] = r
        # the workspace check: the commanded TCP with and without the contact margin, and FK of the state
        for wname, margin, use_state in (("commanded TCP, no margin (old)", 0.0, False),
                                         ("commanded TCP + 4 cm margin", None, False),
                                         ("state FK + commanded TCP + 4 cm margin (default)", None, True)):
            chk = Checks(task, bounds, box, command_margin=margin, use_state=use_state)
            row = {}
            for name, items in [*truth.items(), *((k, corrupted[k]) for k in ("into the table", "3x speed"))]:
                n_ws = sum(1 for it in items if (r := chk.kinematic(it)) is not None and r.code.value == "workspace")
                row[name] = {"rejected": n_ws, "n": len(items)}
            res["workspace variants"][wname] = row
        res["consistency models (not adopted)"] = consistency_study(cal, truth, segs, args.horizon)
        res["physics sensitivity"] = physics_sensitivity(task, cal, checks, args.horizon)
        res["physics calibration"] = calibrate_tactile(cal, horizon=args.horizon, tol=TACTILE_TOL)
        res["joint acceleration estimate"] = acceleration_study(truth, box)
    finally:
        checks.close()
    res["seconds"] = {"data": round(t_data, 1), "total": round(time.perf_counter() - t0, 1)}
    res["bounds"] = {k: bounds[k] for k in ("source", "params", "version")}
    return res


def command(a: dict) -> str:
    return (f"uv run python benchmarks/bench_validity.py --out DIR --tasks {a['task']} --seed-cal {a['seed_cal']} "
            f"--seed-eval {a['seed_eval']} --demos {a['demos']} --rollouts {a['rollouts']} --eval-demos "
            f"{a['eval_demos']} --eval-rollouts {a['eval_rollouts']} --horizon {a['horizon']} "
            f"--per-anchor {a['per_anchor']} --margin {a['margin']} --results benchmarks")


def markdown(results: list[dict]) -> str:
    from tacodata.stages.replay import TACTILE_TOL

    def pct(k, n):
        return f"{k}/{n} ({k / max(1, n):.1%})"

    lines = ["Commands (one per task; each writes `benchmarks/RESULTS-validity-TASK.json`, and `--markdown` "
             "rebuilds this file from every task's JSON there):", ""]
    lines += [f"- `{command(r['args'])}` ({r['seconds']['total']:.0f} s; bounds version "
              f"{r['bounds'].get('version')})" for r in results]
    lines += ["", *goal_status(results)]
    lines += ["",
             "**False rejects on ground truth** (rejected / items):", "",
             "| task | ground truth | tactile | kinematic | filter (either) | replay | replay reasons | "
             "physics (tactile mismatch) | replay with physics | any check |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for name, g in r["ground truth"].items():
            n = g["n"]
            phys = (f" {pct(g['physics']['rejected'], n)} | {pct(g['replay with physics']['rejected'], n)} |"
                    if "physics" in g else " | |") + (f" {pct(g['any']['rejected'], n)} |" if "any" in g else " |")
            lines.append(f"| {r['task']} | {name} | {pct(g['tactile']['rejected'], n)} | "
                         f"{pct(g['kinematic']['rejected'], n)} | {pct(g['filter']['rejected'], n)} | "
                         f"{pct(g['replay']['rejected'], n)} | {_reasons(g['replay']['reasons'])} |" + phys)
    lines += ["", "**Detection of corrupted sim segments** (rejected / copies; tactile corruptions by the "
              "filter's tactile checks and by the replay's physics check, kinematic ones by the filter's kinematic "
              "checks and by the replay; `either` is kinematic or replay):", "",
              "| task | corruption | check | detected | reasons |", "|---|---|---|---|---|"]
    for r in results:
        for kind, c in r["corruptions"].items():
            n = c["n"]
            if kind in TACTILE_CORRUPTIONS:
                extra = f" (+{c['unchanged']} copies unchanged by it, left out)" if c["unchanged"] else ""
                lines.append(f"| {r['task']} | {kind}{extra} | tactile | {pct(c['tactile']['rejected'], n)} | "
                             f"{_reasons(c['tactile']['reasons'])} |")
                if "physics" in c:
                    lines.append(f"| {r['task']} | {kind} | physics | {pct(c['physics']['rejected'], n)} | "
                                 f"{_reasons(c['physics']['reasons'])} |")
                    lines.append(f"| {r['task']} | {kind} | tactile or physics | "
                                 f"{pct(c['tactile or physics']['rejected'], n)} | |")
            else:
                for w in ("kinematic", "replay", "physics"):
                    if w not in c:
                        continue
                    lines.append(f"| {r['task']} | {kind} | {w} | {pct(c[w]['rejected'], n)} | "
                                 f"{_reasons(c[w]['reasons'])} |")
                lines.append(f"| {r['task']} | {kind} | either | {pct(c['any']['rejected'], n)} | |")
    lines += ["", "**Calibration variants** (share rejected by the tactile checks):", "",
              "| task | calibrated on | " + " | ".join(["sim segments", "rollouts before onset", "demos",
                                                         *TACTILE_CORRUPTIONS]) + " |",
              "|---|---|" + "---|" * (3 + len(TACTILE_CORRUPTIONS))]
    for r in results:
        for vname, v in r["calibration variants"].items():
            lines.append(f"| {r['task']} | {vname} | " + " | ".join(f"{v[k]:.1%}" for k in (
                "sim segments", "rollouts before onset", "demos", *TACTILE_CORRUPTIONS)) + " |")
    lines += ["", "**The workspace check** (items rejected for `workspace`):", "",
              "| task | workspace check | sim segments | rollouts before onset | demos | into the table | 3x speed |",
              "|---|---|---|---|---|---|---|"]
    for r in results:
        for wname, row in r.get("workspace variants", {}).items():
            lines.append(f"| {r['task']} | {wname} | " + " | ".join(
                pct(row[k]["rejected"], row[k]["n"]) for k in ("sim segments", "rollouts before onset", "demos",
                                                               "into the table", "3x speed")) + " |")
    lines += ["", "**Tactile–motion consistency models tried, not adopted** (share rejected; threshold 1.5 × the "
              "largest score on the calibration data's own windows; `consistency_study`):", "",
              "| task | model | sim segments | rollouts before onset | demos | swapped fingers | time reversal |",
              "|---|---|---|---|---|---|---|"]
    for r in results:
        for mname, row in r.get("consistency models (not adopted)", {}).items():
            lines.append(f"| {r['task']} | {mname} | " + " | ".join(f"{row[k]:.1%}" for k in (
                "sim segments", "rollouts before onset", "demos", "swapped fingers", "time reversal")) + " |")
    lines += ["", "**The physics check's tolerance** (share of items whose tactile differs from the replayed "
              "physics by more than the tolerance, as a share of a channel's range; the default is marked):", "",
              "| task | items | " + " | ".join(f"{t:g}" + (" (default)" if t == TACTILE_TOL else "")
                                              for t in TOLERANCES) + " | extreme error |",
              "|---|---|" + "---|" * (len(TOLERANCES) + 1)]
    for r in results:
        for name, row in r.get("physics tolerance sweep", {}).items():
            ext = row.get("largest error", row.get("smallest error"))
            which = "largest" if "largest error" in row else "smallest"
            lines.append(f"| {r['task']} | {name} | " + " | ".join(f"{row[str(t)]:.1%}" for t in TOLERANCES) +
                         f" | {which} {ext:.3g} |")
    lines += ["", "**What the physics check holds against** (largest difference per window, share of a channel's "
              "range: median / 95th percentile / maximum; every 6th window of the calibration seed's demos and "
              "rollouts before onset; `physics_sensitivity`):", "",
              "| task | executed by | windows | median | p95 | max |", "|---|---|---|---|---|---|"]
    for r in results:
        for name, row in r.get("physics sensitivity", {}).items():
            lines.append(f"| {r['task']} | {name} | {row['n']} | {row['p50']:.3g} | {row['p95']:.3g} | "
                         f"{row['max']:.3g} |")
    lines += ["", "**The physics check's calibration** (`calibrate_tactile` on the calibration seed: reproduction "
              "error of the real windows through the simulator's controller, share of a channel's range):", "",
              "| task | version | windows | largest error | largest channel p99 | tolerance |",
              "|---|---|---|---|---|---|"]
    for r in results:
        c = r.get("physics calibration")
        if c:
            lines.append(f"| {r['task']} | {c['version']} | {sum(c['source']['windows'].values())} "
                         f"({', '.join(f'{k} {v}' for k, v in c['source']['windows'].items())}) | "
                         f"{c['max_error']:.2g} | {max(c['quantiles']['0.99']):.2g} | {c['tolerance']} |")
    lines += ["", "**The joint-acceleration estimate** (peak |second difference| × fps² per item, rad/s²: 95th "
              "percentile / maximum / items over 10; `acceleration_study`):", "",
              "| task | ground truth | IK, 1 mm / 0.01 rad | IK, 0.1 mm / 0.001 rad | recorded observation.state | "
              "largest change with the tolerance |", "|---|---|---|---|---|---|"]
    for r in results:
        for name, row in r.get("joint acceleration estimate", {}).items():
            cells = [f"{row[k]['p95']:.1f} / {row[k]['max']:.1f} / {row[k]['over 10']}" for k in
                     ("default", "tight", "recorded state")]
            lines.append(f"| {r['task']} | {name} | " + " | ".join(cells) +
                         f" | {row['largest change with the tolerance']:.2f} |")
    return "\n".join(lines) + "\n"


def goal_status(results: list[dict]) -> list[str]:
    """Issue 15's goal from the numbers: <= 5 % of every ground truth rejected by any check, >= 95 % of
    every corruption caught (tactile ones by the bounds or the replay's physics, kinematic ones by
    the filter or the replay), and the same for the filter alone (what data without a restored
    scene gets)."""
    out = ["**Issue 15's goal** (≤ 5 % of each ground truth rejected by any check, ≥ 95 % of each corruption "
           "caught), from the tables below:", ""]
    for r in results:
        g, c = r["ground truth"], r["corruptions"]
        worst_fr = max((v.get("any", v["filter"])["rejected"] / max(1, v["n"]), k) for k, v in g.items())
        caught = {k: (v["tactile or physics"]["rejected"] if "tactile or physics" in v else
                      v["any"]["rejected"] if "any" in v else v["tactile"]["rejected"]) / max(1, v["n"])
                  for k, v in c.items()}
        alone = {k: (v["tactile"] if "tactile" in v else v["kinematic"])["rejected"] / max(1, v["n"])
                 for k, v in c.items()}
        miss = [f"{k} {x:.1%}" for k, x in caught.items() if x < 0.95]
        miss_alone = [f"{k} {x:.1%}" for k, x in alone.items() if x < 0.95]
        ok = worst_fr[0] <= 0.05 and not miss
        out.append(f"- {r['task']}: **{'met' if ok else 'not met'}** with every check (largest false-reject share "
                   f"{worst_fr[0]:.1%}, {worst_fr[1]}; "
                   + (f"below 95 %: {', '.join(miss)}" if miss else "every corruption ≥ 95 %") + "). "
                   + "The filter alone "
                   + (f"misses: {', '.join(miss_alone)}" if miss_alone else "catches every corruption ≥ 95 %")
                   + "; without a restored scene (a real robot's data) the physics check does not run, so the "
                   "tactile corruptions get the filter's rates.")
    return out


def _reasons(c: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="Work directory (datasets and segments are kept, reused).")
    ap.add_argument("--tasks", default="wipe_whiteboard,insert")
    ap.add_argument("--seed-cal", type=int, default=11)
    ap.add_argument("--seed-eval", type=int, default=12)
    ap.add_argument("--demos", type=int, default=8)
    ap.add_argument("--rollouts", type=int, default=24)
    ap.add_argument("--eval-demos", type=int, default=4)
    ap.add_argument("--eval-rollouts", type=int, default=24)
    ap.add_argument("--horizon", type=int, default=12)
    ap.add_argument("--per-anchor", type=int, default=4)
    ap.add_argument("--margin", type=float, default=1.5, help="calibrate's --margin for the bounds under test")
    ap.add_argument("--results", help="Write each task's result here as RESULTS-validity-TASK.json.")
    ap.add_argument("--markdown", help="Write the tables here, from every task's JSON in --results (else this run's).")
    ap.add_argument("--only-markdown", action="store_true", help="Run nothing: rebuild --markdown from --results.")
    args = ap.parse_args()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    results = []
    if not args.only_markdown:
        for t in args.tasks.split(","):
            r = run_task(t, args)
            r["args"] = {**{k: v for k, v in vars(args).items() if k not in ("markdown", "results", "only_markdown")},
                         "task": t}
            results.append(r)
            text = json.dumps(r, indent=1, default=str)
            (Path(args.out) / f"validity-{t}.json").write_text(text)
            if args.results:
                (Path(args.results) / f"RESULTS-validity-{t}.json").write_text(text)
            print(markdown([r]), flush=True)
    if args.markdown:
        if args.results:
            found = {p.stem.removeprefix("RESULTS-validity-"): p
                     for p in Path(args.results).glob("RESULTS-validity-*.json")}
            order = ["wipe_whiteboard", "insert"]
            results = [json.loads(found[t].read_text()) for t in sorted(found, key=lambda t: (
                order.index(t) if t in order else len(order), t))]
        Path(args.markdown).write_text("# Validity checks as classifiers\n\n" + markdown(results))


if __name__ == "__main__":
    main()

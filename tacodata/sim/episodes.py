"""One simulated episode: the scripted expert (demos) or the perturbed base policy (rollouts),
recorded frame by frame, with outcome, keyframes and failure onset read from the simulator."""

from __future__ import annotations

import numpy as np

from tacodata.errors import TacoError
from tacodata.sim.env import WIPE_THRESHOLD, SimEnv, phase_frames

SUCCESS_ERASED = 0.9
INSERT_DEPTH = 0.025        # peg bottom below this height (m) = inserted
INSERT_TOL = 0.004          # peg centre within this of the hole axis (m)


class BasePolicy:
    """The expert with seeded noise and the task's failure mode: on ``wipe_whiteboard`` it often
    presses too lightly from some frame of the wipe on; on ``insert`` it carries a lateral bias
    to the hole, so the peg lands on the chamfer or the rim and jams."""

    def __init__(self, env: SimEnv, seed: int):
        self.env = env
        rng = np.random.default_rng(seed)
        self.rng = rng
        length = env.length
        ph = phase_frames(env.task, length)
        self.offset_from, self.offset = length, np.zeros(3)
        if env.task == "wipe_whiteboard":
            if rng.random() < 0.6:     # too little pressure, from first contact or from mid-wipe on
                self.offset_from = ph["press"] - 1 + int(rng.uniform(0, 0.5) * (ph["wipe_end"] - ph["press"]))
                self.offset = np.array([0, 0, rng.uniform(0.006, 0.016)])
        else:
            ang, mag = rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 0.014)
            self.offset_from = int(round(21 * (length - 1) / 44))
            self.offset = mag * np.array([np.cos(ang), np.sin(ang), 0.0])

    def __call__(self) -> np.ndarray:
        env = self.env
        off = self.offset if env.t + 1 >= self.offset_from else None
        a = env.expert_action(off)
        a[:3] += self.rng.normal(0, 0.0015, 3)
        a[3:6] += self.rng.normal(0, 0.004, 3)
        return a


def run_episode(task: str, seed: int, *, source: str, size: int = 96, length: int | None = None,
                policy_seed: int | None = None, render: bool = True,
                keyframes: str = "progress") -> tuple[dict, dict]:
    """(columns, sidecar) of one episode; ``source`` is ``demo`` (expert) or ``rollout``
    (the perturbed base policy seeded with ``policy_seed``)."""
    columns, side, _ = simulate(task, seed, source=source, size=size, length=length,
                                policy_seed=policy_seed, render=render, keyframes=keyframes)
    return columns, side


def simulate(task: str, seed: int, *, source: str, size: int = 96, length: int | None = None,
             policy_seed: int | None = None, render: bool = True,
             keyframes: str = "progress") -> tuple[dict, dict, list[dict]]:
    """:func:`run_episode` plus the per-frame simulator metrics (contacts, forces, progress)."""
    if source not in ("demo", "rollout"):
        raise TacoError(f"sim: source must be demo or rollout, got {source!r}")
    with SimEnv(task, size=size, render=render) as env:
        return _record(env, task, seed, source, size, length, policy_seed, render, keyframes)


def _record(env: SimEnv, task: str, seed: int, source: str, size: int, length: int | None,
            policy_seed: int | None, render: bool, keyframes: str = "progress") -> tuple[dict, dict, list[dict]]:
    from tacodata.synthetic import CAMERA

    env.reset(seed, length)
    policy = env.expert_action if source == "demo" else BasePolicy(env, seed if policy_seed is None else policy_seed)
    n = env.length
    images = np.zeros((n, size, size, 3), np.uint8)
    tactile, state, action, sim = [], [], [], []
    mets = []
    for _ in range(n):
        if render:
            images[env.t] = env.render()
        tactile.append(env.tactile())
        state.append(env.state())
        sim.append(env.get_state())
        mets.append(env.metrics())
        a = np.asarray(policy(), np.float32).astype(np.float64)   # what is stored is what was applied
        action.append(a)
        env.step(a)
    columns = {
        CAMERA: images,
        "observation.tactile": np.array(tactile, np.float32),
        "observation.state": np.array(state, np.float32),
        "action": np.array(action, np.float32),
        "observation.sim_state": np.array(sim, np.float64),
    }
    side = judge(task, mets, n, keyframes)
    side["source"] = source
    return columns, side, mets


def judge(task: str, mets: list[dict], length: int, keyframes: str = "progress") -> dict:
    """Outcome, keyframes and failure onset from per-frame simulator metrics.

    ``keyframes="progress"`` (the default) gives every keyframe its value: a success has the two
    subtask completions at 0.5 and 1; a failure has the true partial progress it reached
    (:func:`progress_truth`) as an explicit ``[frame, value]`` pair at its onset, so the annotated
    target rises while the task progresses and stalls where it stalls. ``"subtasks"`` is the
    behaviour of datasets written before explicit values: completion frames only, no values.
    """
    if keyframes not in KEYFRAME_MODES:
        raise TacoError(f"sim: keyframes must be one of {', '.join(KEYFRAME_MODES)}, got {keyframes!r}")
    ph = phase_frames(task, length)
    z0 = mets[0]["object"][2]
    lifted = [m["grasped"] and m["object"][2] > z0 + 0.01 for m in mets]
    k1 = next((t for t, v in enumerate(lifted) if v), None)
    if task == "wipe_whiteboard":
        done = [m["erased"] >= SUCCESS_ERASED for m in mets]
        ok = done[-1] and mets[-1]["grasped"]
    else:
        done = [m["peg_bottom"] < INSERT_DEPTH and m["hole_error"] < INSERT_TOL for m in mets]
        ok = done[-1]
    k2 = next((t for t, v in enumerate(done) if v and (k1 is not None and t > k1)), None)
    ok = bool(ok and k1 is not None and k2 is not None)
    frames = [k for k in (k1, k2) if k is not None] if ok else ([k1] if k1 is not None else [])
    onset = -1
    if not ok:
        if k1 is None:
            onset = ph["grasp_closed"]
        elif task == "wipe_whiteboard":
            light = [t for t in range(ph["press"] + 1, min(ph["wipe_end"] + 1, length))
                     if mets[t]["normal_force"] < WIPE_THRESHOLD]
            onset = light[0] if light else ph["press"]
        else:
            from tacodata.sim.scene import HOLE_TOP

            rim = [t for t in range(k1, length) if mets[t]["contact"] and mets[t]["peg_bottom"] > HOLE_TOP - 0.012]
            onset = rim[0] if rim else ph["insert"]
        onset = max(onset, frames[-1] + 1 if frames else 0)
    out = {"outcome": "success" if ok else "failure", "failure_onset": int(onset), "keyframes": frames}
    if keyframes == "subtasks":
        return out
    values = [0.5 * (j + 1) for j in range(len(frames))]
    if not ok and 0 < onset < length:
        truth = progress_truth(task, mets, k1)
        reached = float(np.max(truth[:onset + 1]))
        if reached > (values[-1] if values else 0.0) + 1e-6:
            frames, values = [*frames, int(onset)], [*values, round(reached, 6)]
    out["keyframes"], out["keyframe_values"] = [int(f) for f in frames], [float(v) for v in values]
    return out


KEYFRAME_MODES = ("progress", "subtasks")
APPROACH_SHARE = 0.4        # of the second subtask: bringing the object to where the work starts


def progress_truth(task: str, mets: list[dict], k1: int | None = None) -> np.ndarray:
    """The task's true progress per frame in [0, 1], read from the simulator: 0 to 0.5 while the
    gripper reaches and lifts the object (the reach measured as the closing distance to it),
    then 0.5 plus half of the second subtask's completion: carrying the object to where the work
    starts (:data:`APPROACH_SHARE`, the closing distance to the board's stroke start or the hole
    entrance) and the work itself (the fraction of the mark erased, or the insertion depth below
    the chamfer). Non-decreasing: progress made is not undone by moving away afterwards."""
    n = len(mets)
    if k1 is None:
        z0 = mets[0]["object"][2]
        k1 = next((t for t, m in enumerate(mets) if m["grasped"] and m["object"][2] > z0 + 0.01), None)
    p = np.zeros(n)
    tcp = np.array([m["tcp"] for m in mets])
    obj = np.array([m["object"] for m in mets])
    reach = np.linalg.norm(tcp - obj, axis=1)
    p[:] = 0.45 * np.clip(1 - reach / max(reach[0], 1e-9), 0, 1)
    if k1 is not None:
        p[k1:] = 0.5
        target = _work_start(task, mets[0])
        d = np.linalg.norm(obj[k1:] - target, axis=1)
        approach = np.maximum.accumulate(np.clip(1 - d / max(d[0], 1e-9), 0, 1))
        work = np.maximum.accumulate([_work_done(task, m) for m in mets[k1:]])
        p[k1:] = 0.5 + 0.5 * (APPROACH_SHARE * approach + (1 - APPROACH_SHARE) * work)
    return np.maximum.accumulate(np.clip(p, 0, 1))


def _work_start(task: str, met0: dict) -> np.ndarray:
    """Where the held object's centre is when the work begins: on the board at the stroke's
    start, or in the hole's entrance."""
    if task == "wipe_whiteboard":
        from tacodata.sim.scene import BOARD_HALF, ERASER_HALF

        return np.array([met0["mark_x"], -0.16, 2 * BOARD_HALF[2] + ERASER_HALF[2]])
    from tacodata.sim.scene import CHAMFER, HOLE_TOP, PEG_HALF

    return np.array([*met0["hole"], HOLE_TOP - CHAMFER + PEG_HALF[2]])


def _work_done(task: str, met: dict) -> float:
    """Fraction of the work done: the mark erased (1 at the success threshold), or how far the
    peg's bottom went below the chamfer towards the inserted depth (counted only with the peg
    over the hole: inside the chamfer's outer edge)."""
    if task == "wipe_whiteboard":
        return float(np.clip(met["erased"] / SUCCESS_ERASED, 0, 1))
    from tacodata.sim.scene import CHAMFER, HOLE_HALF, HOLE_TOP, PEG_HALF

    if met["hole_error"] > HOLE_HALF + CHAMFER - PEG_HALF[0]:
        return 0.0
    top = HOLE_TOP - CHAMFER
    return float(np.clip((top - met["peg_bottom"]) / (top - INSERT_DEPTH), 0, 1))

"""One simulated episode: the scripted expert (demos) or the perturbed base policy (rollouts),
recorded frame by frame, with outcome, keyframes and failure onset read from the simulator."""

from __future__ import annotations

import numpy as np

from tacodata.errors import TacoError
from tacodata.sim.env import P_SCHEDULE, SCHEDULES, U_PARAMS, SimEnv, phase_frames
from tacodata.sim.tasks import get
from tacodata.sim.tasks.base import SUBTASK_VALUES
from tacodata.sim.tasks.insert import INSERT_DEPTH, INSERT_TOL  # noqa: F401  (older imports)
from tacodata.sim.tasks.wipe_whiteboard import SUCCESS_ERASED  # noqa: F401

OFFSET_RAMP = 4   # frames over which the smooth schedule's perturbed policy eases its offset in


class BasePolicy:
    """The expert with seeded noise and the task's failure mode (``SimTask.failure_mode``): on
    ``wipe_whiteboard`` it often presses too lightly from some frame of the wipe on; on ``insert``
    it carries a lateral bias to the hole, so the peg lands on the chamfer or the rim and jams.
    It never servoes on force (``SimTask.servo``): on ``wipe_whiteboard_servo`` it presses the
    plan's depth whatever the board."""

    # the smooth schedule's wrist noise (rad per frame, times 0.004): the linear schedule's alone
    # reached the FR3's 10 rad/s^2 on the wrist joints now and then
    ROT_NOISE_SMOOTH = 0.5

    def __init__(self, env: SimEnv, seed: int):
        self.env = env
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.offset_from, self.offset = env.spec.failure_mode(rng, env.length, phase_frames(env.task, env.length),
                                                              env.ud[U_PARAMS].copy())

    def __call__(self) -> np.ndarray:
        env = self.env
        k = env.t + 1 - self.offset_from
        off = self.offset if k >= 0 else None
        smooth = env.ud[U_PARAMS][P_SCHEDULE] == SCHEDULES["smooth"]
        if off is not None and smooth:
            off = off * min(1.0, (k + 1) / OFFSET_RAMP)   # no step in the command (FR3 acceleration)
        a = env.expert_action(off, servo=False)
        a[:3] += self.rng.normal(0, 0.0015, 3)
        a[3:6] += self.rng.normal(0, 0.004, 3) * (self.ROT_NOISE_SMOOTH if smooth else 1.0)
        return a


def run_episode(task: str, seed: int, *, source: str, size: int = 96, length: int | None = None,
                policy_seed: int | None = None, render: bool = True,
                keyframes: str = "progress", outcome_only: bool = False) -> tuple[dict, dict]:
    """(columns, sidecar) of one episode; ``source`` is ``demo`` (expert) or ``rollout``
    (the perturbed base policy seeded with ``policy_seed``). ``outcome_only``: the sidecar row
    of a policy's rollout (:func:`outcome_only_row`)."""
    columns, side, mets = simulate(task, seed, source=source, size=size, length=length,
                                   policy_seed=policy_seed, render=render, keyframes=keyframes)
    return columns, (outcome_only_row(task, side, mets) if outcome_only else side)


def simulate(task: str, seed: int, *, source: str, size: int = 96, length: int | None = None,
             policy_seed: int | None = None, render: bool = True,
             keyframes: str = "progress") -> tuple[dict, dict, list[dict]]:
    """:func:`run_episode` plus the per-frame simulator metrics (contacts, forces, progress)."""
    if source not in ("demo", "rollout"):
        raise TacoError(f"sim: source must be demo or rollout, got {source!r}")
    with SimEnv(task, size=size, render=render) as env:
        env.reset(seed, length)
        if source == "demo":
            policy = env.expert_action
        else:
            policy = BasePolicy(env, seed if policy_seed is None else policy_seed)
        return record_episode(env, lambda obs: policy(), source=source, render=render, keyframes=keyframes)


def observation(env: SimEnv, image: np.ndarray | None, tactile: np.ndarray, state: np.ndarray) -> dict:
    """What a deployed policy sees at this frame (``tacodata.sim.deploy.SimPolicy.act``)."""
    from tacodata.synthetic import CAMERA

    return {CAMERA: image, "observation.state": np.asarray(state, np.float32),
            "observation.tactile": np.asarray(tactile, np.float32), "task": env.spec.instruction,
            "frame_index": env.t, "episode_length": env.length}


def record_episode(env: SimEnv, act, *, source: str, render: bool = True,
                   keyframes: str = "progress") -> tuple[dict, dict, list[dict]]:
    """Run a reset environment to the end of its episode with ``act(obs) -> action`` and record
    (columns, sidecar, per-frame metrics)."""
    from tacodata.synthetic import CAMERA

    n, size = env.length, env.size
    images = np.zeros((n, size, size, 3), np.uint8)
    tactile, state, action, sim = [], [], [], []
    mets = []
    for _ in range(n):
        t = env.t
        if render:
            images[t] = env.render()
        tactile.append(env.tactile())
        state.append(env.state())
        sim.append(env.get_state())
        mets.append(env.metrics())
        obs = observation(env, images[t] if render else None, tactile[-1], state[-1])
        # What is stored is what the policy commanded, rounded to float32 as stored. A binary hand
        # (SimTask.grip_threshold) thresholds the grip when it steps. Storing the executed grip
        # instead did not help (RESULTS-policy.md, session 17).
        a = np.asarray(act(obs), np.float32).astype(np.float64)
        action.append(a)
        env.step(a)
    columns = {
        CAMERA: images,
        "observation.tactile": np.array(tactile, np.float32),
        "observation.state": np.array(state, np.float32),
        "action": np.array(action, np.float32),
        "observation.sim_state": np.array(sim, np.float64),
    }
    side = judge(env.task, mets, n, keyframes)
    side["source"] = source
    return columns, side, mets


EVAL_FIELDS = ("eval_keyframes", "eval_keyframe_values", "eval_failure_onset", "eval_task_score")


def outcome_only_row(task: str, side: dict, mets: list[dict]) -> dict:
    """The sidecar row of a policy's rollout: source rollout, the outcome and nothing else a
    stage reads (no keyframes, no onset), as a real team's rollouts carry. The simulator's
    ground truth goes to the evaluation-only ``eval_*`` fields, which no stage reads."""
    return {"source": "rollout", "outcome": side["outcome"], "failure_onset": -1, "keyframes": [],
            "eval_keyframes": list(side["keyframes"]),
            "eval_keyframe_values": list(side.get("keyframe_values") or []),
            "eval_failure_onset": int(side["failure_onset"]), "eval_task_score": task_score(task, mets)}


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
    spec = get(task)
    ph = phase_frames(task, length)
    k1 = lift_frame(mets)
    done = [spec.done(m) for m in mets]
    k2 = next((t for t, v in enumerate(done) if v and (k1 is not None and t > k1)), None)
    ok = bool(spec.succeeded(mets) and k1 is not None and k2 is not None)
    frames = [k for k in (k1, k2) if k is not None] if ok else ([k1] if k1 is not None else [])
    onset = -1
    if not ok:
        onset = ph["grasp_closed"] if k1 is None else spec.failure_onset(mets, k1, ph, length)
        onset = max(onset, frames[-1] + 1 if frames else 0)
    out = {"outcome": "success" if ok else "failure", "failure_onset": int(onset), "keyframes": frames}
    if keyframes == "subtasks":
        return out
    values = list(SUBTASK_VALUES[:len(frames)])
    if not ok and 0 < onset < length:
        truth = progress_truth(task, mets, k1)
        reached = float(np.max(truth[:onset + 1]))
        if reached > (values[-1] if values else 0.0) + 1e-6:
            frames, values = [*frames, int(onset)], [*values, round(reached, 6)]
    out["keyframes"], out["keyframe_values"] = [int(f) for f in frames], [float(v) for v in values]
    return out


KEYFRAME_MODES = ("progress", "subtasks")
APPROACH_SHARE = 0.4        # of the second subtask: bringing the object to where the work starts


def lift_frame(mets: list[dict]) -> int | None:
    """Keyframe 1: the first frame where both pads touch the object and it is lifted 1 cm."""
    z0 = mets[0]["object"][2]
    return next((t for t, m in enumerate(mets) if m["grasped"] and m["object"][2] > z0 + 0.01), None)


def progress_truth(task: str, mets: list[dict], k1: int | None = None) -> np.ndarray:
    """The task's true progress per frame in [0, 1], read from the simulator: 0 to 0.45 while the
    gripper closes in on the object (its distance to it), 0.5 from the lift on, then 0.5 plus
    half of the second subtask's completion: carrying the object to where the work starts
    (:data:`APPROACH_SHARE`, the closing distance to ``SimTask.work_start``: the stroke's start
    on the board, the hole's entrance) and the work itself (``SimTask.work_done``: the fraction
    of the mark erased, the insertion depth below the chamfer). Non-decreasing: progress made is
    not undone by moving away afterwards."""
    spec = get(task)
    n = len(mets)
    if k1 is None:
        k1 = lift_frame(mets)
    tcp = np.array([m["tcp"] for m in mets])
    obj = np.array([m["object"] for m in mets])
    reach = np.linalg.norm(tcp - obj, axis=1)
    p = 0.45 * np.clip(1 - reach / max(reach[0], 1e-9), 0, 1)
    if k1 is not None and k1 < n:
        d = np.linalg.norm(obj[k1:] - spec.work_start(mets[0]), axis=1)
        approach = np.maximum.accumulate(np.clip(1 - d / max(d[0], 1e-9), 0, 1))
        work = np.maximum.accumulate([spec.work_done(m) for m in mets[k1:]])
        p[k1:] = 0.5 + 0.5 * (APPROACH_SHARE * approach + (1 - APPROACH_SHARE) * work)
    return np.maximum.accumulate(np.clip(p, 0, 1))


def task_score(task: str, mets: list[dict]) -> float:
    """Partial credit the simulator measures at the episode's end (``SimTask.task_score``): the
    fraction of the mark erased, the insertion depth fraction."""
    return get(task).task_score(mets[-1])

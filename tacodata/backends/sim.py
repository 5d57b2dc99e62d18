"""The ``sim`` generator: corrections rolled out in the simulator from the anchor's stored state.

For simulated datasets (with ``observation.sim_state``): each candidate restores the anchor
frame's exact physics state and runs the scripted expert with seeded perturbations (a constant
offset of the commanded position, drawn per candidate, plus per-frame noise), so candidates
range from clean recoveries to repeats of the failure. Video, tactile and state come from the
simulator; the commanded actions are kept as ``action.commanded`` so the labelling model's
actions can be scored against them. ``sim:TASK`` names the task; by default it is the task the
anchor's dataset was recorded in (its ``sim.json``), else the one task with the episode's
instruction. ``sim:retry`` (or ``sim:TASK,retry``) re-times the expert: a correction
from an anchor past the task's retry landmark, with the work not done, restarts the expert there
(the wipe goes back above the stroke's start and wipes again) instead of finishing the expert's
own time-indexed schedule from the anchor's frame. ``sim:aim`` aims the grasp: before
the gripper's scheduled close the offset is held at zero, the target is the object's current x/y
and the commanded step is at most ``AIM_STEP``; a correction from an anchor past the expert's
approach above the object re-enters the schedule's descent at the height the arm is at (at least
``AIM_CLEAR`` above the object), and while its fingertips are more than ``AIM_TOL`` off the object
in x/y the schedule waits (at most ``AIM_WAIT`` frames), so it closes on the object as the expert
does from a reset. Without it the expert follows its schedule from wherever the rollout left the
arm and closes 3–24 mm off the eraser (RESULTS-policy.md, session 13). Words combine:
``sim:TASK,retry,aim``.
"""

from __future__ import annotations

import numpy as np

from tacodata.errors import TacoError

AIM_TOL = 0.003     # m: x/y distance of the fingertips from the object the aimed expert descends within
AIM_CLEAR = 0.04    # m above the object's centre the aimed expert re-enters the descent at least
AIM_STEP = 0.02     # m: the aimed expert's commanded step at most (the FR3's joint accelerations)
AIM_WAIT = 4        # frames the aimed expert's schedule waits for the alignment at most


class SimGenerator:
    name = "sim"
    resources = {"num_cpus": 1, "num_gpus": 0}  # one MuJoCo scene (physics and software rendering) per worker

    def __init__(self, arg: str | None = None, *, offset_std: float = 0.006, noise_std: float = 0.0015,
                 retry: bool = False, aim: bool = False):
        words = [w for w in (arg or "").split(",") if w]
        self.retry = retry or "retry" in words
        self.aim = aim or "aim" in words
        names = [w for w in words if w not in ("retry", "aim")]
        if len(names) > 1:
            raise TacoError(f"sim generator: expected sim:[TASK][,retry][,aim] (one task at most), got sim:{arg}")
        self.task = names[0] if names else None
        if self.task is not None:
            from tacodata.sim.tasks import TASKS  # the registry alone: no MuJoCo

            if self.task not in TASKS:
                raise TacoError(f"sim generator: {self.task!r} is neither a task ({', '.join(TASKS)}) "
                                f"nor an option (retry, aim)")
        self.offset_std = offset_std
        self.noise_std = noise_std
        self._envs: dict = {}

    def _env(self, task: str, size: int):
        from tacodata.sim import restore  # noqa: F401 - checks the simulator imports
        from tacodata.sim.env import SimEnv

        key = (task, size)
        if key not in self._envs:
            self._envs[key] = SimEnv(task, size=size, render=True)
        return self._envs[key]

    def _task(self, anchor) -> str:
        from tacodata.sim.env import TASKS

        if self.task:
            return self.task
        scene = getattr(anchor, "scene", None)
        if scene:
            if scene not in TASKS:
                raise TacoError(f"sim generator: the anchor's dataset was recorded in {scene!r}, not a task "
                                f"({', '.join(TASKS)})")
            return scene
        named = [k for k, v in TASKS.items() if v == anchor.task]
        if len(named) != 1:
            what = "is not a simulated task's" if not named else f"is shared by {', '.join(named)}"
            raise TacoError(f"sim generator: the instruction {anchor.task!r} {what}; "
                            f"name the task with sim:TASK ({', '.join(TASKS)})")
        return named[0]

    def sample(self, anchor, seeds: list[int], horizon: int):
        from tacodata.backends import Segment

        if anchor.sim_state is None:
            raise TacoError("the sim generator needs observation.sim_state (a dataset from `tacodata sim`)")
        task = self._task(anchor)
        env = self._env(task, int(anchor.image.shape[0]))
        out = []
        for s in seeds:
            env.set_state(anchor.sim_state)
            actions, seen = self.run(env, s, horizon, lambda e: (e.render(), e.tactile(), e.state()))
            frames, tactile, state = zip(*seen, strict=True)
            out.append(Segment(frames=np.stack(frames).astype(np.uint8), tactile=np.array(tactile, np.float32),
                               state=np.array(state, np.float32),
                               extra={"action.commanded": np.array(actions, np.float32)}))
        return out

    def run(self, env, seed: int, horizon: int, observe=None) -> tuple[list[np.ndarray], list]:
        """One candidate from ``env``'s current state: ``horizon`` expert steps with the seeded
        offset and noise (``retry``: the expert re-timed to the task's retry landmark; ``aim``: the
        grasp aimed at the object). Returns the ``horizon + 1`` actions (the last is commanded,
        not stepped) and ``observe(env)`` at each frame before its action."""
        rng = np.random.default_rng(seed)
        offset = rng.normal(0, self.offset_std, 3)
        frame = env.retry_frame() if self.retry else float(env.t)   # the expert's schedule frame
        above, close = env.grasp_frames()
        if self.aim and above < frame < close - 1:
            frame = self._reentry(env, frame, above)
        waited = 0
        actions, seen = [], []
        for i in range(horizon + 1):
            hold = False
            if self.aim and frame < close - 1:   # the gripper scheduled open, before the close
                met = env.metrics()
                obj, tcp = np.asarray(met["object"]), np.asarray(met["tcp"])
                hold = frame >= above and waited < AIM_WAIT and np.linalg.norm(tcp[:2] - obj[:2]) > AIM_TOL
                waited += hold
                target = env.expert_target(None, frame)
                target[:2] = obj[:2]
                a = env.action_towards(target, env.scheduled_grip(frame), AIM_STEP)
            else:
                a = env.expert_action(offset, frame)
            a[:3] += rng.normal(0, self.noise_std, 3)
            if observe is not None:
                seen.append(observe(env))
            actions.append(a)
            if i < horizon:
                env.step(a)
                frame += 0 if hold else 1
        return actions, seen

    @staticmethod
    def _reentry(env, frame: float, above: float) -> float:
        """The schedule frame in the expert's descent onto the object (from ``above`` to the
        anchor's ``frame``) whose height is the arm's commanded height now, or AIM_CLEAR above
        the object if that is lower: the aimed correction goes on from there, not from below it."""
        from tacodata.sim.env import U_POS

        want = max(float(env.ud[U_POS][2]), float(env.metrics()["object"][2]) + AIM_CLEAR)
        for f in np.arange(frame, above, -0.25):
            if env.expert_target(None, f)[2] >= want:
                return float(f)
        return float(above)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

"""What one simulated task is: its objects, the expert's plan, the scene's bookkeeping, the
metrics, the base policy's failure mode and the ground truth (outcome, keyframes, onset,
progress, task score). :class:`tacodata.sim.env.SimEnv` and the episode recorder are generic and
ask the task for everything task-specific, so a new task is one new module registered in
:mod:`tacodata.sim.tasks`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

SUBTASK_VALUES = (0.5, 1.0)     # progress at the grasp and at the second subtask's completion


class SimTask(ABC):
    """Base class; subclasses set the class attributes and implement the abstract methods."""

    name: str = ""
    instruction: str = ""
    subtasks: tuple[str, ...] = ()
    object_joint: str = ""      # the free joint of the object the gripper picks up
    # landmark name -> waypoint index, for failure onsets and the base policy's schedule
    phases: dict[str, int] = {}
    # the landmark a correction anchored after it, with the work not done, restarts the expert at
    # (SimEnv.retry_frame, the sim generator's ``retry``); None: the expert continues its schedule
    retry: str | None = None
    # None: the gripper command in [0, 1] sets the finger opening continuously (0.7 leaves a 24 mm
    # peg loose); a number: commands above it close fully and the rest open, as a hand driven by
    # grasp/open primitives does
    grip_threshold: float | None = None
    # the last waypoint's frame: the schedule has schedule_end + 1 frames, the default episode
    # length, and another length stretches it by (length - 1) / schedule_end
    schedule_end: int = 44

    # --- scene ---------------------------------------------------------------------------------
    @abstractmethod
    def objects_xml(self) -> str:
        """MJCF of the task's objects, inserted into the world body."""

    def bind(self, env) -> dict:
        """Model ids the task needs at run time, looked up once per environment."""
        return {}

    @abstractmethod
    def place(self, env, rng: np.random.Generator, params: np.ndarray) -> None:
        """Place the objects at seeded random positions and write the plan parameters
        ``params[1:]`` (``params[0]`` is the episode length)."""

    def sync_model(self, env) -> None:
        """Model fields that follow the state (a moved hole, a faded mark)."""
        return None  # optional hook: nothing by default

    def after_step(self, env) -> None:
        """Task physics outside MuJoCo, after each frame's physics (e.g. the mark fading)."""
        return None  # optional hook: nothing by default

    # --- plan ----------------------------------------------------------------------------------
    @abstractmethod
    def waypoints(self, params: np.ndarray) -> list[tuple]:
        """The expert's waypoints on the task's schedule (frames 0 to :attr:`schedule_end`, 45 frames
        unless a task says otherwise): (frame, x, y, z, gripper)."""

    def servo(self, env, target: np.ndarray, t1: float) -> np.ndarray:
        """The expert's TCP target for schedule frame ``t1`` corrected from what it measures now
        (a force servo); the plan's ``target`` unchanged by default."""
        return target

    # --- metrics -------------------------------------------------------------------------------
    def contact_metrics(self, env, out: dict) -> None:
        """Add the task's contact quantities and state to the per-frame metrics."""
        return None  # optional hook: nothing by default

    @abstractmethod
    def done(self, met: dict) -> bool:
        """The second subtask is complete in this frame."""

    def succeeded(self, mets: list[dict]) -> bool:
        """Success at the end of the episode."""
        return bool(self.done(mets[-1]))

    @abstractmethod
    def failure_onset(self, mets: list[dict], k1: int, phases: dict, length: int) -> int:
        """The frame the failure starts, for an episode that grasped at ``k1``."""

    @abstractmethod
    def work_start(self, met0: dict) -> np.ndarray:
        """Where the held object's centre is when the second subtask's work begins."""

    @abstractmethod
    def work_done(self, met: dict) -> float:
        """Fraction of the second subtask's work done in this frame, in [0, 1]."""

    @abstractmethod
    def task_score(self, met: dict) -> float:
        """Partial credit at the end of an episode, in [0, 1]."""

    # --- the base policy -----------------------------------------------------------------------
    @abstractmethod
    def failure_mode(self, rng: np.random.Generator, length: int, phases: dict,
                     params: np.ndarray) -> tuple[int, np.ndarray]:
        """(first frame, offset in m) of the base policy's error on the commanded position: the
        task's failure mode, drawn per rollout. ``params``: the scene's plan parameters."""

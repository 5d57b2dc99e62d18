"""tacodata.sim.tasks: one Task object per simulated scene; a new task is one module and one
registration, and the generic SimEnv, base policy and ground truth work for it unchanged."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from tacodata.errors import TacoError  # noqa: E402
from tacodata.sim import TASKS, SimEnv  # noqa: E402
from tacodata.sim import tasks as registry  # noqa: E402
from tacodata.sim.episodes import simulate  # noqa: E402
from tacodata.sim.tasks.wipe_whiteboard import WipeWhiteboard  # noqa: E402


def test_registry_names_every_task_and_its_instruction():
    assert set(TASKS) >= {"wipe_whiteboard", "insert"}
    for name, instruction in TASKS.items():
        t = registry.get(name)
        assert t.name == name and t.instruction == instruction and len(t.subtasks) == 2
    with pytest.raises(TacoError, match="unknown task 'nope'"):
        registry.get("nope")
    with pytest.raises(ValueError, match="taken"):
        registry.register(WipeWhiteboard())


class _HighBoard(WipeWhiteboard):
    """A new task in a few lines: the wipe with a mark that fades only above 45 N (the expert presses 30-35 N)."""

    name = "wipe_hard_test"
    instruction = "wipe the stubborn mark off the whiteboard"

    def after_step(self, env):
        met = env.metrics()
        if met["normal_force"] >= 45.0:
            super().after_step(env)


@pytest.fixture
def new_task():
    t = registry.register(_HighBoard())
    yield t
    registry.REGISTRY.pop(t.name)
    registry.TASKS.pop(t.name)


def test_a_new_task_is_one_class_and_one_registration(new_task):
    assert TASKS["wipe_hard_test"] == new_task.instruction
    with SimEnv("wipe_hard_test", render=False) as env:
        assert env.spec is new_task
    cols, side, mets = simulate("wipe_hard_test", 3, source="demo", render=False)
    base_cols, base_side, base_mets = simulate("wipe_whiteboard", 3, source="demo", render=False)
    assert base_side["outcome"] == "success"
    # the same scene and plan; the stricter fading erases less (the task's own physics ran)
    assert np.array_equal(cols["observation.sim_state"][0], base_cols["observation.sim_state"][0])
    assert mets[-1]["erased"] < 0.5 < base_mets[-1]["erased"] and side["outcome"] == "failure"

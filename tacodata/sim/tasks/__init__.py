"""The simulated tasks, one module each, registered by name.

A new task is a :class:`~tacodata.sim.tasks.base.SimTask` subclass in its own module and one
:func:`register` call here; ``tacodata sim NEW_TASK``, :class:`tacodata.sim.SimEnv`, the base
policy, the ground truth and :mod:`tacodata.sim.deploy` then work for it unchanged.
"""

from __future__ import annotations

from tacodata.errors import TacoError
from tacodata.sim.tasks.base import SimTask
from tacodata.sim.tasks.insert import Insert
from tacodata.sim.tasks.insert_grip import InsertGrip
from tacodata.sim.tasks.insert_grip_hold import InsertGripHold
from tacodata.sim.tasks.insert_press import InsertPress
from tacodata.sim.tasks.insert_touch import InsertTouch
from tacodata.sim.tasks.wipe_whiteboard import WipeWhiteboard
from tacodata.sim.tasks.wipe_whiteboard_narrow import WipeWhiteboardNarrow
from tacodata.sim.tasks.wipe_whiteboard_press import WipeWhiteboardPress
from tacodata.sim.tasks.wipe_whiteboard_servo import WipeWhiteboardServo
from tacodata.sim.tasks.wipe_whiteboard_spring import WipeWhiteboardSpring
from tacodata.sim.tasks.wipe_whiteboard_touch import WipeWhiteboardHeight, WipeWhiteboardTouch

REGISTRY: dict[str, SimTask] = {}
TASKS: dict[str, str] = {}       # name -> instruction (the dataset's task string)


def register(task: SimTask) -> SimTask:
    if not task.name or task.name in REGISTRY:
        raise ValueError(f"sim task name {task.name!r} is empty or taken")
    REGISTRY[task.name] = task
    TASKS[task.name] = task.instruction
    return task


def get(name: str) -> SimTask:
    """The registered task ``name``; an unknown name is a TacoError listing the known ones."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise TacoError(f"sim: unknown task {name!r} (known: {', '.join(REGISTRY)})") from None


register(WipeWhiteboard())
register(Insert())
# variants where what only touch reveals is randomised (issue 16 item 4); the tasks above keep
# their parameters, so earlier datasets stay reproducible
register(WipeWhiteboardTouch())
register(InsertTouch())
register(WipeWhiteboardHeight())
register(WipeWhiteboardSpring())
register(WipeWhiteboardServo())   # the spring board with an expert that servoes on force
register(WipeWhiteboardPress())   # the servo board with the eraser within ± 5 mm: the grasp needs no aim
register(WipeWhiteboardNarrow())  # the servo board erasing only at 15–40 N: π₀ in issue 16's 25–50 %
register(InsertPress())           # insert_touch with the peg and the hole within ± 5 mm
register(InsertGrip())            # insert_press grasped 34 mm below the top: the grasp survives a close 20 mm high
register(InsertGripHold())        # insert_grip with 15 frames after the insertion: time for a correction from a jam

__all__ = ["REGISTRY", "TASKS", "SimTask", "get", "register"]

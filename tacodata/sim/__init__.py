"""The embedded default: a simulated FR3 with fingertip force–torque sensors in MuJoCo.

    ds = generate("wipe_whiteboard", "out/sim", demos=2, rollouts=4, seed=0, size=96)
    env = restore_frame(ds, 10)          # or restore(task, ds.column("observation.sim_state")[10])
    env.step(env.expert_action()); env.render(); env.tactile()

Tasks (:data:`TASKS`, one :class:`~tacodata.sim.tasks.base.SimTask` module each in
:mod:`tacodata.sim.tasks`): ``wipe_whiteboard`` (grasp an eraser, wipe a mark that fades only
under enough normal force; failure: too little pressure), ``insert`` (grasp a peg, insert it into
a chamfered square hole with 1.5 mm clearance; failure: misalignment and jamming), and their
touch variants ``wipe_whiteboard_spring`` (a board of hidden stiffness: the policy benchmark's
task), ``wipe_whiteboard_servo`` (the same board, an expert that servoes on the measured
force), ``wipe_whiteboard_touch`` and ``wipe_whiteboard_height`` (hidden board height) and
``insert_touch`` (hidden block height).

Deploying any policy (``reset()``, ``act(obs)``): :mod:`tacodata.sim.deploy` (``record``,
``evaluate``).
"""

from tacodata.sim.env import FPS, TASKS, SimEnv, restore, restore_frame
from tacodata.sim.record import generate


def normal_force(tactile):
    """Force the two pads push along the approach axis (N), e.g. the eraser's pressure on the
    board when the gripper points at it: left fx + right fx."""
    return tactile[..., 0] + tactile[..., 6]


def lateral_force(tactile):
    """Magnitude (N) of the net force across the approach axis that the pads apply to the held
    object; a jammed peg shows it."""
    import numpy as np

    return np.hypot(tactile[..., 7] - tactile[..., 1], tactile[..., 8] - tactile[..., 2])


__all__ = ["FPS", "TASKS", "SimEnv", "generate", "lateral_force", "normal_force", "restore", "restore_frame"]

"""MJCF of the table scene: the FR3 from :mod:`tacodata.robot`, a table, a fixed front camera and
the objects of one task (primitive geometry only, from the task's ``objects_xml``)."""

from __future__ import annotations

import numpy as np

from tacodata.robot import mjcf_arm

# Task geometry lives with each task (tacodata/sim/tasks/); re-exported here for older imports.
from tacodata.sim.tasks.insert import BLOCK_HALF, CHAMFER, HOLE_HALF, HOLE_TOP, PEG_HALF  # noqa: E402, F401
from tacodata.sim.tasks.wipe_whiteboard import (  # noqa: E402, F401
    BOARD_HALF,
    BOARD_POS,
    ERASER_HALF,
    MARK_CELLS,
    MARK_HALF_LEN,
)


def _camera(pos, target) -> str:
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    xy = " ".join(f"{v:.6f}" for v in (*right, *up))
    return f'<camera name="front" pos="{pos[0]} {pos[1]} {pos[2]}" xyaxes="{xy}" fovy="50"/>'


def scene_xml(task: str, size: int = 96) -> str:
    """The full MJCF of ``task``'s scene; the offscreen buffer fits ``size`` px images.

    No shadows: with Mesa's software renderer they cost ~10x the rest of a frame."""
    bodies, acts, sensors = mjcf_arm()
    from tacodata.sim.tasks import get

    objects = get(task).objects_xml()
    return f"""<mujoco model="fr3_{task}">
<compiler angle="radian" autolimits="true"/>
<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>
<size nuserdata="64"/>
<visual><global offwidth="{max(size, 64)}" offheight="{max(size, 64)}"/><quality shadowsize="0"/>
  <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>
<asset>
  <texture name="grid" type="2d" builtin="checker" rgb1="0.42 0.33 0.25" rgb2="0.4 0.31 0.23" width="64" height="64"/>
  <material name="wood" texture="grid" texrepeat="6 6"/>
</asset>
<worldbody>
  <light pos="0.6 -0.4 1.5" dir="-0.2 0.3 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
  <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.3 0.32 0.35 1"/>
  <geom name="table" type="box" size="0.55 0.6 0.02" pos="0.45 0 -0.02" material="wood"/>
  <geom name="robot_base" type="cylinder" size="0.09 0.02" pos="0 0 0.02" rgba="0.9 0.9 0.92 1"
        contype="0" conaffinity="0"/>
  {_camera((1.02, 0.0, 0.42), (0.5, 0.0, 0.06))}
  <body name="base" pos="0 0 0">{bodies}</body>
  {objects}
</worldbody>
<actuator>{acts}</actuator>
<sensor>{sensors}</sensor>
</mujoco>"""

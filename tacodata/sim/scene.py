"""MJCF of the table scene: the FR3 from :mod:`tacodata.robot`, a table, a fixed front camera and
the objects of one task (primitive geometry only)."""

from __future__ import annotations

import numpy as np

from tacodata.robot import mjcf_arm

# Whiteboard task geometry (m). The mark is a strip of cells along y that fade under pressure.
BOARD_POS = (0.55, 0.0)
BOARD_HALF = (0.11, 0.2, 0.005)
MARK_CELLS = 10
MARK_HALF_LEN = 0.1
ERASER_HALF = (0.02, 0.045, 0.02)
# Peg-in-hole geometry: square peg, square hole with a chamfered entrance.
PEG_HALF = (0.012, 0.012, 0.04)
HOLE_HALF = 0.0135           # 1.5 mm clearance per side
HOLE_TOP = 0.05
CHAMFER = 0.006
BLOCK_HALF = 0.05


def _camera(pos, target) -> str:
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    xy = " ".join(f"{v:.6f}" for v in (*right, *up))
    return f'<camera name="front" pos="{pos[0]} {pos[1]} {pos[2]}" xyaxes="{xy}" fovy="50"/>'


def _wipe_objects() -> str:
    bx, by = BOARD_POS
    cells = []
    step = 2 * MARK_HALF_LEN / MARK_CELLS
    for i in range(MARK_CELLS):
        y = -MARK_HALF_LEN + step * (i + 0.5)
        cells.append(f'<geom name="mark{i}" type="box" size="0.016 {step / 2:.5f} 0.0003" '
                     f'pos="{bx} {y:.5f} {2 * BOARD_HALF[2] + 0.0003}" rgba="0.1 0.25 0.85 1" '
                     f'contype="0" conaffinity="0"/>')
    return f"""
<geom name="board" type="box" size="{BOARD_HALF[0]} {BOARD_HALF[1]} {BOARD_HALF[2]}"
      pos="{bx} {by} {BOARD_HALF[2]}" rgba="0.97 0.97 0.97 1" friction="0.35 0.005 0.0001"/>
<geom name="board_frame" type="box" size="{BOARD_HALF[0] + 0.008} {BOARD_HALF[1] + 0.008} 0.003"
      pos="{bx} {by} 0.002" rgba="0.55 0.55 0.6 1" contype="0" conaffinity="0"/>
{''.join(cells)}
<body name="eraser" pos="0.45 -0.2 {ERASER_HALF[2] + 0.001}">
  <freejoint name="eraser"/>
  <geom name="eraser" type="box" size="{ERASER_HALF[0]} {ERASER_HALF[1]} {ERASER_HALF[2] * 0.55}"
        pos="0 0 {ERASER_HALF[2] * 0.45}" mass="0.08" rgba="0.8 0.15 0.1 1" friction="1.2 0.02 0.001"/>
  <geom name="eraser_felt" type="box" size="{ERASER_HALF[0]} {ERASER_HALF[1]} {ERASER_HALF[2] * 0.45}"
        pos="0 0 {-ERASER_HALF[2] * 0.55}" mass="0.02" rgba="0.8 0.75 0.6 1" friction="0.35 0.005 0.0001"
        solref="0.01 1"/>
</body>"""


def _insert_objects() -> str:
    h, t, c, b = HOLE_HALF, HOLE_TOP, CHAMFER, BLOCK_HALF
    geoms = []
    rgba = "0.75 0.55 0.3 1"
    for k, (ax, sgn) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1)]):
        # Each side: a lower wall up to t - c at |u| >= h, an upper wall at |u| >= h + c, and a
        # 45-degree chamfer box whose face runs from (h, t - c) to (h + c, t). Walls normal to x
        # span the block; walls normal to y fit between them.
        for name, inner, z0, z1 in (("low", h, 0.0, t - c), ("up", h + c, t - c, t)):
            hw = (b - inner) / 2
            across = b if ax == 0 else inner
            size = (hw, across, (z1 - z0) / 2) if ax == 0 else (across, hw, (z1 - z0) / 2)
            pos = [0.0, 0.0, (z0 + z1) / 2]
            pos[ax] = sgn * (inner + hw)
            geoms.append(f'<geom name="hole_{k}_{name}" type="box" size="{size[0]:.5f} {size[1]:.5f} {size[2]:.5f}" '
                         f'pos="{pos[0]:.5f} {pos[1]:.5f} {pos[2]:.5f}" rgba="{rgba}"/>')
        thick = 0.004
        n_out = np.array([sgn, 0.0, -1.0]) if ax == 0 else np.array([0.0, sgn, -1.0])
        n_out /= np.linalg.norm(n_out)
        mid = np.array([0.0, 0.0, t - c / 2])
        mid[ax] = sgn * (h + c / 2)
        centre = mid + n_out * thick
        length = h + c
        if ax == 0:
            quat = f"{np.cos(-sgn * np.pi / 8):.6f} 0 {np.sin(-sgn * np.pi / 8):.6f} 0"
            size = f"{c * np.sqrt(2) / 2:.5f} {length:.5f} {thick:.5f}"
        else:
            quat = f"{np.cos(sgn * np.pi / 8):.6f} {np.sin(sgn * np.pi / 8):.6f} 0 0"
            size = f"{length:.5f} {c * np.sqrt(2) / 2:.5f} {thick:.5f}"
        geoms.append(f'<geom name="hole_{k}_chamfer" type="box" size="{size}" quat="{quat}" '
                     f'pos="{centre[0]:.5f} {centre[1]:.5f} {centre[2]:.5f}" rgba="0.9 0.7 0.4 1"/>')
    return f"""
<body name="block" pos="0.55 0.12 0">
  {''.join(geoms)}
  <site name="hole" pos="0 0 {t}" size="0.003" rgba="0 0 0 0"/>
</body>
<body name="peg" pos="0.5 -0.12 {PEG_HALF[2] + 0.001}">
  <freejoint name="peg"/>
  <geom name="peg" type="box" size="{PEG_HALF[0]} {PEG_HALF[1]} {PEG_HALF[2]}" mass="0.1"
        rgba="0.2 0.55 0.25 1" friction="1.0 0.01 0.001"/>
</body>"""


def scene_xml(task: str, size: int = 96) -> str:
    """The full MJCF of ``task``'s scene; the offscreen buffer fits ``size`` px images.

    No shadows: with Mesa's software renderer they cost ~10x the rest of a frame."""
    bodies, acts, sensors = mjcf_arm()
    objects = {"wipe_whiteboard": _wipe_objects, "insert": _insert_objects}[task]()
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

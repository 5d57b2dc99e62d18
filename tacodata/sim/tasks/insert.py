"""``insert``: grasp a square peg and insert it into a chamfered square hole with 1.5 mm clearance.
Failure mode: misalignment and jamming."""

from __future__ import annotations

import numpy as np

from tacodata.sim.tasks.base import SimTask

# Peg-in-hole geometry (m): square peg, square hole with a chamfered entrance.
PEG_HALF = (0.012, 0.012, 0.04)
HOLE_HALF = 0.0135           # 1.5 mm clearance per side
HOLE_TOP = 0.05
CHAMFER = 0.006
BLOCK_HALF = 0.05
INSERT_DEPTH = 0.025         # peg bottom below this height = inserted
INSERT_TOL = 0.004           # peg centre within this of the hole axis


def block_xml(h: float = HOLE_HALF, t: float = HOLE_TOP, c: float = CHAMFER, b: float = BLOCK_HALF,
              bottom: float = 0.0) -> str:
    """The block with its square hole: per side a lower wall up to t - c at |u| >= h, an upper
    wall at |u| >= h + c, and a 45-degree chamfer box whose face runs from (h, t - c) to (h + c, t).
    Walls normal to x span the block; walls normal to y fit between them. The walls start at
    ``bottom`` (below 0: hidden in the table, for a block whose height varies)."""
    geoms = []
    rgba = "0.75 0.55 0.3 1"
    for k, (ax, sgn) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1)]):
        for name, inner, z0, z1 in (("low", h, bottom, t - c), ("up", h + c, t - c, t)):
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
</body>"""


class Insert(SimTask):
    name = "insert"
    instruction = "pick up the green peg and insert it into the square hole"
    subtasks = ("grasp the peg", "insert the peg")
    object_joint = "peg"
    phases = {"grasp_above": 1, "grasp_closed": 3, "insert": 6, "insert_end": 7}
    peg_half = PEG_HALF
    hole_half, hole_top, chamfer = HOLE_HALF, HOLE_TOP, CHAMFER
    max_bias = 0.014             # m of lateral bias the base policy carries at most
    peg_spread = hole_spread = 0.02   # m; the peg and the hole are placed uniformly within ± this in x and y
    grasp_depth = 0.014          # m; the TCP closes this far below the peg's top

    def objects_xml(self) -> str:
        p = self.peg_half
        return block_xml(self.hole_half, self.hole_top, self.chamfer) + f"""
<body name="peg" pos="0.5 -0.12 {p[2] + 0.001}">
  <freejoint name="peg"/>
  <geom name="peg" type="box" size="{p[0]} {p[1]} {p[2]}" mass="0.1"
        rgba="0.2 0.55 0.25 1" friction="1.0 0.01 0.001"/>
</body>"""

    def bind(self, env) -> dict:
        m = env.model
        blk = m.body("block").id
        return {"peg": env.geom_id("peg"), "block": {g for g in range(m.ngeom) if m.geom_bodyid[g] == blk},
                "hole_body": blk}

    def place(self, env, rng, params) -> None:
        d, e = self.peg_spread, self.hole_spread
        px, py = 0.45 + rng.uniform(-d, d), -0.15 + rng.uniform(-d, d)
        hx, hy = 0.56 + rng.uniform(-e, e), 0.12 + rng.uniform(-e, e)
        q = env.data.qpos
        q[env.obj:env.obj + 3] = (px, py, q[env.obj + 2])
        env.model.body_pos[env.handles["hole_body"]][:2] = hx, hy
        params[1:5] = px, py, hx, hy

    def sync_model(self, env) -> None:
        from tacodata.sim.env import U_PARAMS

        env.model.body_pos[env.handles["hole_body"]][:2] = env.ud[U_PARAMS][3:5]

    def block_z(self, params) -> float:
        """How far the block is raised (m) from its nominal height."""
        return 0.0

    def waypoints(self, params) -> list[tuple]:
        from tacodata.sim.env import START_POS

        px, py, hx, hy = params[1:5]
        grasp = below = 2 * self.peg_half[2] - self.grasp_depth   # TCP height above the peg's bottom
        top = self.hole_top + self.block_z(params)
        return [(0, *START_POS, 0), (8, px, py, grasp + 0.08, 0), (13, px, py, grasp, 0), (16, px, py, grasp, 1),
                (21, px, py, 0.2, 1), (29, hx, hy, top + below + 0.02, 1),
                (32, hx, hy, top + below + 0.005, 1), (42, hx, hy, below + 0.015, 1),
                (44, hx, hy, below + 0.015, 1)]

    def contact_metrics(self, env, out: dict) -> None:
        import mujoco

        from tacodata.sim.env import U_PARAMS

        m, d, h = env.model, env.data, env.handles
        lateral, contact, f6 = np.zeros(2), False, np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g = {int(c.geom1), int(c.geom2)}
            if h["peg"] in g and g & h["block"]:
                mujoco.mj_contactForce(m, d, i, f6)
                frame = c.frame.reshape(3, 3)
                world = frame.T @ f6[:3]
                lateral += world[:2]
                contact = True
        obj = out["object"]
        out["contact"] = contact
        out["peg_bottom"] = float(obj[2] - self.peg_half[2])
        out["hole_error"] = float(np.linalg.norm(obj[:2] - env.ud[U_PARAMS][3:5]))
        out["lateral_force"] = float(np.linalg.norm(lateral))
        out["hole"] = env.ud[U_PARAMS][3:5].copy()
        out["hole_z"] = float(self.block_z(env.ud[U_PARAMS]))

    def done(self, met) -> bool:
        return met["peg_bottom"] < INSERT_DEPTH + met["hole_z"] and met["hole_error"] < INSERT_TOL

    def failure_onset(self, mets, k1, phases, length) -> int:
        """The first frame of peg–block contact while the peg is still above the hole."""
        rim = [t for t in range(k1, length)
               if mets[t]["contact"] and mets[t]["peg_bottom"] > self.hole_top + mets[t]["hole_z"] - 0.012]
        return rim[0] if rim else phases["insert"]

    def work_start(self, met0) -> np.ndarray:
        return np.array([*met0["hole"], self.hole_top + met0["hole_z"] - self.chamfer + self.peg_half[2]])

    def depth(self, met) -> float:
        """How far the peg's bottom went below the chamfer towards the inserted depth, in [0, 1];
        0 unless the peg is over the hole (inside the chamfer's outer edge)."""
        if met["hole_error"] > self.hole_half + self.chamfer - self.peg_half[0]:
            return 0.0
        top = self.hole_top + met["hole_z"] - self.chamfer
        return float(np.clip((top - met["peg_bottom"]) / (top - INSERT_DEPTH - met["hole_z"]), 0, 1))

    def work_done(self, met) -> float:
        return self.depth(met)

    def task_score(self, met) -> float:
        """The insertion depth fraction (1 when inserted)."""
        return 1.0 if self.done(met) else self.depth(met)

    def failure_mode(self, rng, length, phases, params):
        """A lateral bias of 0 to :attr:`max_bias` to the hole, in a random direction, from the
        lift on: the peg lands on the chamfer or the rim and jams."""
        ang, mag = rng.uniform(0, 2 * np.pi), rng.uniform(0.0, self.max_bias)
        return int(round(21 * (length - 1) / self.schedule_end)), mag * np.array([np.cos(ang), np.sin(ang), 0.0])

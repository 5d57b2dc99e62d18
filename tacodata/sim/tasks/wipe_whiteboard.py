"""``wipe_whiteboard``: grasp an eraser and wipe a mark that fades only under enough normal force.
Failure mode: too little pressure."""

from __future__ import annotations

import numpy as np

from tacodata.sim.tasks.base import SimTask

# Geometry (m). The mark is a strip of cells along y that fade under pressure.
BOARD_POS = (0.55, 0.0)
BOARD_HALF = (0.11, 0.2, 0.005)
MARK_CELLS = 10
MARK_HALF_LEN = 0.1
ERASER_HALF = (0.02, 0.045, 0.02)
WIPE_THRESHOLD = 8.0             # N of eraser-board normal force below which the mark does not fade
WIPE_DEPTH = 0.005               # m the expert commands below first contact
SUCCESS_ERASED = 0.9
STROKE_Y = (-0.16, 0.16)         # the stroke along the mark


class WipeWhiteboard(SimTask):
    name = "wipe_whiteboard"
    instruction = "pick up the eraser and wipe the blue mark off the whiteboard"
    subtasks = ("grasp the eraser", "wipe off the mark")
    object_joint = "eraser"
    phases = {"grasp_above": 1, "grasp_closed": 3, "approach": 5, "press": 6, "wipe_end": 7}
    retry = "approach"                # lift back above the stroke's start, press again, wipe
    wipe_threshold = WIPE_THRESHOLD   # N; a variant may ask for a firmer press
    board_half_z = BOARD_HALF[2]      # m; a variant may stand the board higher (room to lower it)
    eraser_spread = 0.02              # m; the eraser is placed uniformly within ± this in x and y

    def objects_xml(self) -> str:
        return f"""
{self.board_xml()}
{self.frame_xml()}
{self.mark_xml()}
{self.eraser_xml()}"""

    def board_xml(self, collide: str = "") -> str:
        """The board's surface; ``collide``: extra contype/conaffinity attributes (a variant's)."""
        bx, by = BOARD_POS
        hz = self.board_half_z
        return (f'<geom name="board"{collide} type="box" size="{BOARD_HALF[0]} {BOARD_HALF[1]} {hz}"\n'
                f'      pos="{bx} {by} {hz}" rgba="0.97 0.97 0.97 1" friction="0.35 0.005 0.0001"/>')

    def frame_xml(self) -> str:
        bx, by = BOARD_POS
        return (f'<geom name="board_frame" type="box" size="{BOARD_HALF[0] + 0.008} {BOARD_HALF[1] + 0.008} 0.003"\n'
                f'      pos="{bx} {by} 0.002" rgba="0.55 0.55 0.6 1" contype="0" conaffinity="0"/>')

    def mark_xml(self) -> str:
        """The mark: a strip of cells on the board's surface (visual only; ``after_step`` fades them)."""
        bx = BOARD_POS[0]
        step = 2 * MARK_HALF_LEN / MARK_CELLS
        return "".join(f'<geom name="mark{i}" type="box" size="0.016 {step / 2:.5f} 0.0003" '
                       f'pos="{bx} {-MARK_HALF_LEN + step * (i + 0.5):.5f} {2 * self.board_half_z + 0.0003}" '
                       f'rgba="0.1 0.25 0.85 1" contype="0" conaffinity="0"/>' for i in range(MARK_CELLS))

    def eraser_xml(self, felt_collide: str = "") -> str:
        """The eraser: a free body, a hard grip block above a soft felt."""
        return f"""<body name="eraser" pos="0.45 -0.2 {ERASER_HALF[2] + 0.001}">
  <freejoint name="eraser"/>
  <geom name="eraser" type="box" size="{ERASER_HALF[0]} {ERASER_HALF[1]} {ERASER_HALF[2] * 0.55}"
        pos="0 0 {ERASER_HALF[2] * 0.45}" mass="0.08" rgba="0.8 0.15 0.1 1" friction="1.2 0.02 0.001"/>
  <geom name="eraser_felt"{felt_collide} type="box" size="{ERASER_HALF[0]} {ERASER_HALF[1]} {ERASER_HALF[2] * 0.45}"
        pos="0 0 {-ERASER_HALF[2] * 0.55}" mass="0.02" rgba="0.8 0.75 0.6 1" friction="0.35 0.005 0.0001"
        solref="0.01 1"/>
</body>"""

    def bind(self, env) -> dict:
        m, gid = env.model, env.geom_id
        marks = [gid(f"mark{i}") for i in range(MARK_CELLS)]
        return {"board": gid("board"), "eraser": {gid("eraser"), gid("eraser_felt")}, "felt": gid("eraser_felt"),
                "marks": marks, "mark_rgba": m.geom_rgba[marks[0]].copy(),
                "board_rgba": m.geom_rgba[gid("board")].copy()}

    def place(self, env, rng, params) -> None:
        from tacodata.sim.env import U_MEM

        d = self.eraser_spread
        ex, ey, mx = 0.40 + rng.uniform(-d, d), -0.27 + rng.uniform(-d, d), 0.55
        q = env.data.qpos
        q[env.obj:env.obj + 3] = (ex, ey, q[env.obj + 2])
        params[1:4] = ex, ey, mx
        env.ud[U_MEM][:MARK_CELLS] = 1.0

    def sync_model(self, env) -> None:
        from tacodata.sim.env import U_MEM

        h = env.handles
        for i, g in enumerate(h["marks"]):
            a = float(np.clip(env.ud[U_MEM][i], 0, 1))
            env.model.geom_rgba[g] = a * h["mark_rgba"] + (1 - a) * h["board_rgba"]

    def board_top(self, params) -> float:
        """Height of the board's surface (m)."""
        return 2 * self.board_half_z

    def waypoints(self, params) -> list[tuple]:
        from tacodata.sim.env import START_POS

        ex, ey, mx = params[1], params[2], params[3]
        grasp = 2 * ERASER_HALF[2] - 0.014
        contact = self.board_top(params) + 2 * ERASER_HALF[2] - 0.014
        press = contact - WIPE_DEPTH
        y0, y1 = STROKE_Y
        return [(0, *START_POS, 0), (8, ex, ey, grasp + 0.08, 0), (13, ex, ey, grasp, 0), (16, ex, ey, grasp, 1),
                (20, ex, ey, grasp + 0.07, 1), (27, mx, y0, contact + 0.03, 1), (31, mx, y0, press, 1),
                (41, mx, y1, press, 1), (44, mx, y1, contact + 0.06, 1)]

    def contact_metrics(self, env, out: dict) -> None:
        import mujoco

        from tacodata.sim.env import U_MEM, U_PARAMS

        m, d, h = env.model, env.data, env.handles
        normal, contact, f6 = 0.0, False, np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g = {int(c.geom1), int(c.geom2)}
            if h["board"] in g and g & h["eraser"]:
                mujoco.mj_contactForce(m, d, i, f6)
                normal += abs(f6[0])
                contact = True
        out["contact"] = contact
        out["mark_x"] = float(env.ud[U_PARAMS][3])
        out["board_top"] = float(self.board_top(env.ud[U_PARAMS]))
        out["normal_force"] = normal
        out["erased"] = float(1 - np.mean(np.clip(env.ud[U_MEM][:MARK_CELLS], 0, 1)))

    def after_step(self, env) -> None:
        """Cells under the eraser's felt fade when the normal force exceeds the threshold."""
        from tacodata.sim.env import U_MEM, U_PARAMS

        met = env.metrics()
        if not self.erases(met["normal_force"]):
            return
        fade = min(1.0, (met["normal_force"] - self.wipe_threshold) / self.wipe_threshold)
        d, felt = env.data, env.handles["felt"]
        pos, rot = d.geom_xpos[felt], d.geom_xmat[felt].reshape(3, 3)
        step = 2 * MARK_HALF_LEN / MARK_CELLS
        bx = env.ud[U_PARAMS][3]
        for i in range(MARK_CELLS):
            local = rot.T @ (np.array([bx, -MARK_HALF_LEN + step * (i + 0.5), pos[2]]) - pos)
            if abs(local[0]) < ERASER_HALF[0] + 0.01 and abs(local[1]) < ERASER_HALF[1]:
                env.ud[U_MEM][i] *= 1.0 - 0.75 * fade

    def done(self, met) -> bool:
        return met["erased"] >= SUCCESS_ERASED

    def succeeded(self, mets) -> bool:
        return bool(self.done(mets[-1]) and mets[-1]["grasped"])

    def erases(self, force: float) -> bool:
        """Whether an eraser–board normal force (N) fades the mark."""
        return force >= self.wipe_threshold

    def failure_onset(self, mets, k1, phases, length) -> int:
        """The first frame of the wipe where the eraser's press does not erase."""
        bad = [t for t in range(phases["press"] + 1, min(phases["wipe_end"] + 1, length))
               if not self.erases(mets[t]["normal_force"])]
        return bad[0] if bad else phases["press"]

    def work_start(self, met0) -> np.ndarray:
        return np.array([met0["mark_x"], STROKE_Y[0], met0["board_top"] + ERASER_HALF[2]])

    def work_done(self, met) -> float:
        """The fraction of the mark erased, 1 at the success threshold."""
        return float(np.clip(met["erased"] / SUCCESS_ERASED, 0, 1))

    def task_score(self, met) -> float:
        """The fraction of the mark erased."""
        return float(np.clip(met["erased"], 0, 1))

    def failure_mode(self, rng, length, phases, params):
        """Too little pressure (60 % of rollouts): the command lifts 6–16 mm from first contact
        or from mid-wipe on."""
        if rng.random() < 0.6:
            start = phases["press"] - 1 + int(rng.uniform(0, 0.5) * (phases["wipe_end"] - phases["press"]))
            return start, np.array([0, 0, rng.uniform(0.006, 0.016)])
        return length, np.zeros(3)

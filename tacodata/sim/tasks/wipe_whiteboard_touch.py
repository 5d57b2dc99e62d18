"""``wipe_whiteboard_touch``: the wipe with what only touch reveals randomised per episode: the
board's height (lowered by 0 to 8 mm, 1–2 px at 64 px) and its friction. The expert knows the board; the
scripted base policy plans with the nominal height, so on a lowered board it skims (too little
pressure). A learned policy has to find the board by touch.
"""

from __future__ import annotations

import numpy as np

from tacodata.sim.tasks.wipe_whiteboard import MARK_CELLS, WipeWhiteboard

HEIGHT_RANGE = (-0.008, 0.0)       # m, board surface offset from nominal (lowered: a raised board costs the expert)
FRICTION_RANGE = (0.25, 0.5)       # board sliding friction (nominal 0.35)
P_HEIGHT, P_FRICTION = 4, 5        # plan-parameter slots


class WipeWhiteboardTouch(WipeWhiteboard):
    name = "wipe_whiteboard_touch"
    instruction = "pick up the eraser and wipe the blue mark off the whiteboard, whatever its height"
    height_range = HEIGHT_RANGE

    def bind(self, env) -> dict:
        h = super().bind(env)
        m = env.model
        h["board_z"] = float(m.geom_pos[h["board"]][2])
        h["mark_z"] = float(m.geom_pos[h["marks"][0]][2])
        return h

    def place(self, env, rng, params) -> None:
        super().place(env, rng, params)          # the same object positions as wipe_whiteboard's seed
        params[P_HEIGHT] = rng.uniform(*self.height_range)
        params[P_FRICTION] = rng.uniform(*FRICTION_RANGE)

    def sync_model(self, env) -> None:
        from tacodata.sim.env import U_PARAMS

        super().sync_model(env)
        p, h, m = env.ud[U_PARAMS], env.handles, env.model
        m.geom_pos[h["board"]][2] = h["board_z"] + p[P_HEIGHT]
        m.geom_friction[h["board"]][0] = p[P_FRICTION]
        for g in h["marks"][:MARK_CELLS]:
            m.geom_pos[g][2] = h["mark_z"] + p[P_HEIGHT]

    def board_top(self, params) -> float:
        return 2 * self.board_half_z + float(params[P_HEIGHT])

    def failure_mode(self, rng, length, phases, params):
        """Plans with the nominal board: its command is off by minus the board's offset from the
        approach to the board on."""
        return phases["press"] - 1, np.array([0.0, 0.0, -float(params[P_HEIGHT])])


class WipeWhiteboardHeight(WipeWhiteboardTouch):
    """``wipe_whiteboard_height``: a thicker board (40 mm, so it can sit up to 30 mm lower without
    meeting the table) at a hidden height, lowered by 0–30 mm (3–4 px at 64 px). The scripted base
    policy plans with the middle of the range and fails on low boards. Kept as a measured negative
    result (docs/sim.md): a learned policy, with or without tactile, finds the height by sight."""

    name = "wipe_whiteboard_height"
    board_half_z = 0.02
    height_range = (-0.030, 0.0)

    def failure_mode(self, rng, length, phases, params):
        """Plans with the middle of the height range: too deep on a high board, too light on a low one."""
        mid = 0.5 * (self.height_range[0] + self.height_range[1])
        return phases["press"] - 1, np.array([0.0, 0.0, mid - float(params[P_HEIGHT])])

"""``wipe_whiteboard_spring``: the wipe on a board of hidden stiffness. The board rides on a
vertical spring (stiffness 3.5–25 kN/m, log-uniform per episode), so the same press gives 22 N on
a soft board and 50 N on a stiff one, and it looks the same until it is pressed. The mark fades only
under a firm and even press, 15–45 N: lighter, the felt skims; harder, it drags and streaks
(this variant's material model, docs/sim.md). The expert knows the stiffness and presses to about
33 N. A policy that presses to one depth on every board fails on soft or stiff boards; the force
is what tells them apart.
"""

from __future__ import annotations

import numpy as np

from tacodata.sim.tasks.wipe_whiteboard_touch import WipeWhiteboardTouch

STIFFNESS_RANGE = (3500.0, 25000.0)   # N/m of the board's spring mount, drawn log-uniform
MAX_FORCE = 45.0                      # N above which the felt streaks instead of erasing
# extra press depth (m) the expert adds for a stiffness (N/m): measured to land near 33 N
EXTRA_DEPTH = ((3500.0, 0.012), (4000.0, 0.010), (6000.0, 0.004), (20000.0, -0.002), (25000.0, -0.003))
P_STIFFNESS = 6                       # plan-parameter slot
MID_STIFFNESS = float(np.sqrt(STIFFNESS_RANGE[0] * STIFFNESS_RANGE[1]))   # what a plan without the board assumes


class WipeWhiteboardSpring(WipeWhiteboardTouch):
    name = "wipe_whiteboard_spring"
    instruction = "pick up the eraser and wipe the blue mark off the whiteboard, pressing firmly but not too hard"
    height_range = (0.0, 0.0)
    wipe_threshold = 15.0
    max_force = MAX_FORCE             # N; a variant may narrow the window from above

    def objects_xml(self) -> str:
        """The original scene with the board and its mark in a body on a vertical spring. The
        board collides only with the eraser's felt (it must not rest on the table)."""
        mount = ('<body name="board_mount" gravcomp="1">'
                 f'<joint name="board_spring" type="slide" axis="0 0 1" stiffness="{STIFFNESS_RANGE[1]}" '
                 'damping="60" range="-0.04 0.001" limited="true" armature="0.5"/>'
                 f'{self.board_xml(' contype="2" conaffinity="2"')}{self.mark_xml()}</body>')
        return f"{mount}\n{self.frame_xml()}\n{self.eraser_xml(' conaffinity="3"')}"

    def bind(self, env) -> dict:
        h = super().bind(env)
        h["spring"] = env.model.joint("board_spring").id
        return h

    def place(self, env, rng, params) -> None:
        super().place(env, rng, params)
        lo, hi = np.log(STIFFNESS_RANGE)
        params[P_STIFFNESS] = float(np.exp(rng.uniform(lo, hi)))

    def sync_model(self, env) -> None:
        from tacodata.sim.env import U_PARAMS

        super().sync_model(env)
        env.model.jnt_stiffness[env.handles["spring"]] = env.ud[U_PARAMS][P_STIFFNESS]

    def extra_depth(self, params) -> float:
        """0 for the frames-only plan (``phase_frames`` passes no stiffness)."""
        if len(params) <= P_STIFFNESS or params[P_STIFFNESS] <= 0:
            return 0.0
        return depth_for(params[P_STIFFNESS])

    def waypoints(self, params) -> list[tuple]:
        """The original plan, the two pressing waypoints deeper (or shallower) by the stiffness's
        extra depth."""
        extra = self.extra_depth(params)
        press = (self.phases["press"], self.phases["wipe_end"])
        plan = super().waypoints(params)
        return [(f, x, y, z - extra, g) if i in press else (f, x, y, z, g) for i, (f, x, y, z, g) in enumerate(plan)]

    def erases(self, force: float) -> bool:
        """Within the window: above ``max_force`` the felt streaks instead."""
        return self.wipe_threshold <= force <= self.max_force

    def failure_mode(self, rng, length, phases, params):
        """Plans for a board of middle stiffness: too hard on a stiff board, too light on a soft one."""
        return phases["press"] - 1, np.array([0.0, 0.0, self.extra_depth(params) - depth_for(MID_STIFFNESS)])


def depth_for(stiffness: float) -> float:
    """The expert's extra press depth (m) for a board stiffness (N/m), interpolated in log stiffness."""
    k, d = np.array(EXTRA_DEPTH).T
    return float(np.interp(np.log(stiffness), np.log(k), d))

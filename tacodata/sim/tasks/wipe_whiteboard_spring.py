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


class WipeWhiteboardSpring(WipeWhiteboardTouch):
    name = "wipe_whiteboard_spring"
    instruction = "pick up the eraser and wipe the blue mark off the whiteboard, pressing firmly but not too hard"
    height_range = (0.0, 0.0)
    wipe_threshold = 15.0

    def objects_xml(self) -> str:
        """The original scene with the board and its mark moved into a body on a vertical spring.
        The board collides only with the eraser's felt (it must not rest on the table)."""
        s = super().objects_xml()
        board = s[s.index('<geom name="board" '):s.index('<geom name="board_frame"')]
        s = s.replace(board, "")
        cells = s[s.index('<geom name="mark0"'):s.index('<body name="eraser"')]
        s = s.replace(cells, "")
        board = board.replace('<geom name="board" ', '<geom name="board" contype="2" conaffinity="2" ', 1)
        s = s.replace('<geom name="eraser_felt" ', '<geom name="eraser_felt" conaffinity="3" ', 1)
        mount = ('<body name="board_mount" gravcomp="1">'
                 f'<joint name="board_spring" type="slide" axis="0 0 1" stiffness="{STIFFNESS_RANGE[1]}" '
                 'damping="60" range="-0.04 0.001" limited="true" armature="0.5"/>'
                 f"{board}{cells}</body>\n")
        return mount + s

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
        k, d = np.array(EXTRA_DEPTH).T
        return float(np.interp(np.log(params[P_STIFFNESS]), np.log(k), d))

    def waypoints(self, params) -> list[tuple]:
        """The original plan, the two pressing waypoints deeper (or shallower) by the stiffness's
        extra depth."""
        extra = self.extra_depth(params)
        plan = super().waypoints(params)
        return [(f, x, y, z - extra, g) if i in (6, 7) else (f, x, y, z, g) for i, (f, x, y, z, g) in enumerate(plan)]

    def after_step(self, env) -> None:
        """Above MAX_FORCE the felt streaks: no fading this frame."""
        if env.metrics()["normal_force"] > MAX_FORCE:
            return
        super().after_step(env)

    def failure_mode(self, rng, length, phases, params):
        """Plans for a board of middle stiffness: too hard on a stiff board, too light on a soft one."""
        mid = params.copy()
        mid[P_STIFFNESS] = float(np.sqrt(STIFFNESS_RANGE[0] * STIFFNESS_RANGE[1]))
        return phases["press"] - 1, np.array([0.0, 0.0, self.extra_depth(params) - self.extra_depth(mid)])

    def failure_onset(self, mets, k1, phases, length) -> int:
        """The first frame of the wipe pressing outside the erasing window (too light or too hard)."""
        bad = [t for t in range(phases["press"] + 1, min(phases["wipe_end"] + 1, length))
               if not self.wipe_threshold <= mets[t]["normal_force"] <= MAX_FORCE]
        return bad[0] if bad else phases["press"]

"""``wipe_whiteboard_servo``: the spring board (``wipe_whiteboard_spring``: hidden stiffness
3.5–25 kN/m, the mark fades only at 15–45 N), with an expert that does not know the stiffness.
It plans the press depth of a board of middle stiffness and, from the press on, servoes on the
force its fingertips measure: each frame it lifts the commanded height by the force above its
target, or presses by the force below it. So "too hard → lift, too light → press" is in every
demonstration and every correction the ``sim`` generator imagines, as a function of the tactile
signal a policy sees, instead of a depth that only the stiffness (which no policy sees) decides.

The scripted base policy (``BasePolicy``) does not servo: it presses the middle board's depth,
too hard on stiff boards and too light on soft ones, as ``wipe_whiteboard_spring``'s does.
"""

from __future__ import annotations

import numpy as np

from tacodata.sim.tasks.wipe_whiteboard_spring import MID_STIFFNESS, WipeWhiteboardSpring, depth_for

TARGET_FORCE = 33.0        # N the servo presses to, in the 15–45 N erasing window (at 30 N one board of 12 erased 0.89)
CONTACT_FORCE = 3.0        # N of measured press below which the eraser is not on the board
# N per m of commanded depth: the press's measured slope through the position-controlled arm,
# 1.1 N/mm on the softest board and 2.3 N/mm on middle and stiff ones (the arm's own
# compliance dominates; docs/sim.md). The servo's gain is 1 / SERVO_STIFFNESS, so it closes
# about 90 % of the force error per frame on a stiff board and 45 % on the softest.
SERVO_STIFFNESS = 2500.0
MAX_CHANGE = 0.004         # m the servo moves the commanded depth per frame at most
SEARCH_STEP = 0.002        # m deeper per frame while the press window finds no contact


def press_force(tactile: np.ndarray) -> float:
    """The press the fingertips feel (N): the two pads' force along the finger, which is the
    board's push on the held eraser (within about 2 N of the eraser–board normal force)."""
    return float(tactile[0] + tactile[6])


class WipeWhiteboardServo(WipeWhiteboardSpring):
    name = "wipe_whiteboard_servo"
    instruction = "pick up the eraser and wipe the blue mark off the whiteboard, pressing firmly but not too hard"

    def extra_depth(self, params) -> float:
        """The middle board's extra depth, whatever this board's stiffness: the plan knows no
        stiffness, the servo finds the force."""
        return depth_for(MID_STIFFNESS)

    def servo(self, env, target, t1):
        """From the frame before the press waypoint to the stroke's end: the commanded height
        moved by (measured - TARGET_FORCE) / SERVO_STIFFNESS (up when pressing too hard), at most
        MAX_CHANGE, or SEARCH_STEP deeper without contact; the plan's x and y. Afterwards the
        plan's lift, never down again."""
        from tacodata.sim.env import U_POS

        frames = env._plan[0]
        press, end = frames[self.phases["press"]], frames[self.phases["wipe_end"]]
        z_cmd = float(env.ud[U_POS][2])
        out = np.array(target, float)
        if t1 > end:
            out[2] = max(out[2], z_cmd)
        elif t1 >= press - 1:
            force = press_force(env.tactile())
            if force < CONTACT_FORCE:
                out[2] = min(out[2], z_cmd - SEARCH_STEP)
            else:
                out[2] = z_cmd + float(np.clip((force - TARGET_FORCE) / SERVO_STIFFNESS, -MAX_CHANGE, MAX_CHANGE))
        return out

    def failure_mode(self, rng, length, phases, params):
        """No offset: the base policy's error is not servoing (``BasePolicy`` passes servo=False)."""
        return length, np.zeros(3)

"""``wipe_whiteboard_narrow``: ``wipe_whiteboard_servo`` (hidden stiffness, an expert that servoes
on force) with the mark fading only at 15–NARROW_MAX_FORCE N instead of 15–45 N. Why: on the servo
board the 24-demo π₀ succeeds 57 % with task score 0.70 (RESULTS-policy.md, session 34), above
issue 16 item 4's 25–50 % and with less than 0.30 of task score left to gain, so the goal's
π₀ + 0.30 cannot be met there at all. The servo expert presses 29–32 N on average and peaks under
42 N, so it still erases (100 of 100 scenes); a press that overshoots, which only the fingertips
feel, now streaks the mark.
"""

from __future__ import annotations

from tacodata.sim.tasks.wipe_whiteboard_servo import WipeWhiteboardServo

NARROW_MAX_FORCE = 40.0   # N above which the felt streaks


class WipeWhiteboardNarrow(WipeWhiteboardServo):
    name = "wipe_whiteboard_narrow"
    max_force = NARROW_MAX_FORCE

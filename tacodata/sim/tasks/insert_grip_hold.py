"""``insert_grip_hold``: ``insert_grip`` with 15 more frames after the expert's insertion, in which
it holds the peg where it is. Why: on ``insert_grip`` the value model's anchors at a jam land at
frames 32–41 of 45, and a correction that lifts off and re-inserts (``sim:retry``) takes about 12
frames, so it ends past the episode and a deployed policy never has those frames
(benchmarks/RESULTS-policy.md, session 17, section 5). Here the expert's schedule and its timing
are ``insert_grip``'s frame for frame; the episode is 60 frames and a policy has until frame 59 to
insert. ``insert_grip`` keeps its 45 frames, so earlier datasets stay reproducible.
"""

from __future__ import annotations

from tacodata.sim.tasks.insert_grip import InsertGrip

HOLD_FRAMES = 15


class InsertGripHold(InsertGrip):
    name = "insert_grip_hold"
    schedule_end = InsertGrip.schedule_end + HOLD_FRAMES

    def waypoints(self, params) -> list[tuple]:
        """``insert_grip``'s waypoints, then the last one held until :attr:`schedule_end`."""
        pts = super().waypoints(params)
        return [*pts, (self.schedule_end, *pts[-1][1:])]

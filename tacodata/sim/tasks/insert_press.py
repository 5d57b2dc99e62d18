"""``insert_press``: ``insert_touch`` (2.5 mm clearance, a 10 mm chamfer, the block's height hidden
within ± 8 mm) with the peg and the hole placed within ± 5 mm instead of ± 20 mm. Why: the 6-demo
π₀ never grasps the ``insert`` peg (1–2 px wide at 64 px) nor aims at its hole, so its failures are
perception and imitation, which no touch can see (issue 16 item 4). The intent, as with
``wipe_whiteboard_press``: a policy that goes to one place grasps the peg and meets the hole
within the chamfer, leaving the contact (the block's height, which only touch reveals). Measured,
it does not get there yet: π₀ goes to one place 7 / 10 mm off the peg and loses the grasp in
most scenes (benchmarks/RESULTS-policy.md, session 14).
"""

from __future__ import annotations

from tacodata.sim.tasks.insert_touch import InsertTouch

PRESS_SPREAD = 0.005   # m


class InsertPress(InsertTouch):
    name = "insert_press"
    instruction = "pick up the green peg and insert it into the square hole in front of it, whatever its height"
    peg_spread = hole_spread = PRESS_SPREAD

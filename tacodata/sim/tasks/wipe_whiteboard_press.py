"""``wipe_whiteboard_press``: ``wipe_whiteboard_servo`` (hidden stiffness, an expert that servoes
on force) with the eraser placed within ± 5 mm instead of ± 20 mm. Why: the 6-demo π₀ does not
aim its grasp at the eraser (the slope of its TCP on the eraser's position at the gripper's close
is 0.0–0.2, the expert's 1.0; ``policy_probe.py reach``), so on the servo board most of its
failures were the grasp and its consequences (no grasp, dropped, a stroke held off-centre), which
no touch can see. Here a policy that goes to one place grasps, and what is left to learn is the
press, the failure the method is for (issue 16 item 4).
"""

from __future__ import annotations

from tacodata.sim.tasks.wipe_whiteboard_servo import WipeWhiteboardServo

PRESS_ERASER_SPREAD = 0.005   # m


class WipeWhiteboardPress(WipeWhiteboardServo):
    name = "wipe_whiteboard_press"
    eraser_spread = PRESS_ERASER_SPREAD

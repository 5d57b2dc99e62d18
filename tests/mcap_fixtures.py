"""Writers of small ROS 2 / JSON MCAP recordings with known signals, for the MCAP tests.

The ROS 2 message definitions are registered by hand (no ROS installation): each text holds
the message's fields and its dependencies as ``MSG:`` blocks, as rosbag2 stores them.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

NS = 1_000_000_000
SEP = "=" * 80 + "\n"
HEADER = SEP + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
MSGDEFS = {
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n" + HEADER,
    "sensor_msgs/msg/Image": ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                              "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + HEADER),
    "sensor_msgs/msg/JointState": ("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                                   "float64[] velocity\nfloat64[] effort\n" + HEADER),
    "geometry_msgs/msg/WrenchStamped": ("std_msgs/Header header\nWrench wrench\n" + HEADER + SEP
                                        + "MSG: geometry_msgs/Wrench\nVector3 force\nVector3 torque\n" + SEP
                                        + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"),
    "std_msgs/msg/Float64MultiArray": ("MultiArrayLayout layout\nfloat64[] data\n" + SEP
                                       + "MSG: std_msgs/MultiArrayLayout\nMultiArrayDimension[] dim\n"
                                       "uint32 data_offset\n" + SEP
                                       + "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\n"
                                       "uint32 stride\n"),
    "std_msgs/msg/String": "string data\n",
}
ARM = [f"fr3_joint{i}" for i in range(1, 8)]
FINGERS = ["fr3_finger_joint1", "fr3_finger_joint2"]
T0 = 1_700_000_000 * NS  # recordings start at a realistic Unix time


def header(t: int) -> dict:
    return {"stamp": {"sec": t // NS, "nanosec": t % NS}, "frame_id": ""}


# Known signals (t in seconds since T0).
def joint_value(t: float) -> np.ndarray:
    """Arm joints then fingers."""
    return np.array([0.1 * (j + 1) * np.sin(t + j) for j in range(7)] + [0.02 + 0.01 * np.sin(t)] * 2)


def wrench_value(t: float, side: int) -> np.ndarray:
    """Linear in t, so a centred window mean equals the value at the window's centre."""
    return np.array([1.0 + side, -2.0, 5.0 + 3.0 * t, 0.1 * t, 0.0, -0.05 * (side + 1)])


def action_value(t: float) -> np.ndarray:
    return np.array([0.01 * t, -0.02, 0.003, 0.0, 0.1, -0.1, 1.0 if t > 1.0 else 0.0])


def image_value(i: int) -> int:
    """Camera frame i is one uniform grey level (JPEG keeps it within a step or two)."""
    return (40 + 23 * i) % 220


def write_ros2(path: Path, *, seconds: float = 2.0, cam_hz: float = 30.0, joint_hz: float = 100.0,
               ft_hz: float = 1000.0, action_hz: float = 20.0, raw_image: bool = False, size=(24, 32),
               skip_topics=(), empty_topics=(), shuffle_joint_state=False, markers=None,
               cam_gap: tuple[float, float] | None = None, chunk_size: int = 1024 * 1024) -> Path:
    """A ROS 2 recording: camera, joint states, two wrench streams, an action stream.

    ``markers``: list of (t_seconds, text) on ``/episode`` as std_msgs/String.
    ``cam_gap``: (from, to) seconds without camera frames (to test the max-age rule).
    """
    from mcap_ros2.writer import Writer

    rng = np.random.default_rng(0)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size)
        sch = {k: w.register_msgdef(k, v) for k, v in MSGDEFS.items()}

        def stamps(hz):
            n = int(round(seconds * hz)) + 1
            return [T0 + int(round(k * NS / hz)) for k in range(n)]

        msgs = []  # (t, topic, schema, payload)
        if "/camera/front" not in skip_topics and "/camera/front" not in empty_topics:
            for i, t in enumerate(stamps(cam_hz)):
                ts = (t - T0) / NS
                if cam_gap and cam_gap[0] <= ts < cam_gap[1]:
                    continue
                h, wd = size
                img = np.full((h, wd, 3), image_value(i), np.uint8)
                if raw_image:
                    img[..., 0] = 255 - image_value(i)   # B: distinct channels catch a BGR/RGB mix-up
                    img[..., 2] = image_value(i)         # R
                    msgs.append((t, "/camera/front", "sensor_msgs/msg/Image",
                                 {"header": header(t), "height": h, "width": wd, "encoding": "bgr8",
                                  "is_bigendian": 0, "step": wd * 3, "data": img.tobytes()}))
                else:
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
                    msgs.append((t, "/camera/front", "sensor_msgs/msg/CompressedImage",
                                 {"header": header(t), "format": "jpeg", "data": buf.tobytes()}))
        if "/joint_states" not in skip_topics and "/joint_states" not in empty_topics:
            names = ARM + FINGERS
            for t in stamps(joint_hz):
                v = joint_value((t - T0) / NS)
                order = rng.permutation(len(names)) if shuffle_joint_state else np.arange(len(names))
                msgs.append((t, "/joint_states", "sensor_msgs/msg/JointState",
                             {"header": header(t), "name": [names[i] for i in order],
                              "position": [float(v[i]) for i in order], "velocity": [], "effort": []}))
        for side, topic in enumerate(("/ft/left", "/ft/right")):
            if topic in skip_topics or topic in empty_topics:
                continue
            for t in stamps(ft_hz):
                v = wrench_value((t - T0) / NS, side)
                msgs.append((t, topic, "geometry_msgs/msg/WrenchStamped",
                             {"header": header(t), "wrench": {"force": dict(zip("xyz", v[:3], strict=True)),
                                                              "torque": dict(zip("xyz", v[3:], strict=True))}}))
        if "/action" not in skip_topics and "/action" not in empty_topics:
            for t in stamps(action_hz):
                msgs.append((t, "/action", "std_msgs/msg/Float64MultiArray",
                             {"layout": {"dim": [], "data_offset": 0},
                              "data": [float(x) for x in action_value((t - T0) / NS)]}))
        for ts, text in markers or []:
            t = T0 + int(round(ts * NS))
            msgs.append((t, "/episode", "std_msgs/msg/String", {"data": text}))
        for topic in empty_topics:  # a channel that exists but carries no messages
            w._writer.register_channel(topic, "cdr", sch["std_msgs/msg/String"].id)
        msgs.sort(key=lambda m: m[0])
        for t, topic, schema, payload in msgs:
            w.write_message(topic, sch[schema], payload, log_time=t, publish_time=t)
        w.finish()
    return path


MAPPING = {
    "fps": 10,
    "image_size": [24, 32],
    "task": "insert the peg",
    "cameras": {"front": {"topic": "/camera/front"}},
    "state": {"topic": "/joint_states", "joints": ARM, "gripper": FINGERS},
    "tactile": {"left": {"topic": "/ft/left"}, "right": {"topic": "/ft/right"}},
    "action": {"topic": "/action", "field": "data"},
    "robot": {"robot": "fr3", "action_space": "delta_ee"},
}


def write_mapping(path: Path, **changes) -> Path:
    import yaml

    raw = json.loads(json.dumps(MAPPING))
    raw.update(changes)
    path.write_text(yaml.safe_dump(raw))
    return path

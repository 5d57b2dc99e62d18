"""MCAP → dataset: ROS 2 recordings written with the mcap writers (message definitions registered
by hand), ingested, and compared with the known signals at the grid times."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tacodata.errors import TacoError

# ---- recordings with known signals (ROS 2 message definitions registered by hand: the
# message's fields plus its dependencies as MSG: blocks, as rosbag2 stores them; no ROS install) ----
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
               cam_gap: tuple[float, float] | None = None, chunk_size: int = 1024 * 1024,
               log_jitter_ns: int = 0, texture: bool = False, crcs: bool = True) -> Path:
    """A ROS 2 recording: camera, joint states, two wrench streams, an action stream.

    ``markers``: list of (t_seconds, text) on ``/episode`` as std_msgs/String.
    ``cam_gap``: (from, to) seconds without camera frames (to test the max-age rule).
    ``log_jitter_ns``: sensor log times lag the header stamps by a random 0..jitter (transport delay).
    """
    from mcap_ros2.writer import Writer

    rng = np.random.default_rng(0)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, enable_crcs=crcs)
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
                if texture:  # camera-like content for benchmarks (JPEG cost grows with detail)
                    img = (img + rng.integers(0, 60, (h, wd, 3))).astype(np.uint8)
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
            late = log_jitter_ns and topic != "/action"     # the controller logs its own commands on time
            log = t + (int(rng.integers(0, log_jitter_ns)) if late else 0)
            w.write_message(topic, sch[schema], payload, log_time=log, publish_time=log)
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



def cli(*args: str) -> tuple[int, str, str]:
    """Run ``tacodata.cli.main`` in-process: (exit code, stdout, stderr). An uncaught exception
    (a traceback for the user) propagates and fails the test."""
    from tacodata.cli import main

    out, err = io.StringIO(), io.StringIO()
    argv = sys.argv
    sys.argv = ["tacodata", *map(str, args)]
    code = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                main()
        except SystemExit as exc:
            code = int(exc.code or 0)
        finally:
            sys.argv = argv
    # Warnings raised in tacodata's own code would reach the user's terminal: count them as stderr.
    shown = "".join(f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}\n" for w in caught
                    if "/tacodata/" in w.filename.replace("\\", "/"))
    return code, out.getvalue(), err.getvalue() + shown


def assert_error(code: int, err: str, *words: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for w in words:
        assert w in lines[0], lines[0]


def stamps(hz: float, seconds: float) -> np.ndarray:
    n = int(round(seconds * hz)) + 1
    return np.array([T0 + int(round(k * NS / hz)) for k in range(n)], np.int64)


def previous(times: np.ndarray, t: int) -> int:
    return int(max(s for s in times if s <= t))


@pytest.fixture(scope="module")
def ros2_dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("ros2")
    write_ros2(d / "run.mcap", seconds=2.0, cam_hz=24.0, joint_hz=30.0, ft_hz=1000.0, action_hz=20.0)
    write_mapping(d / "map.yaml")
    code, out, err = cli("ingest", d / "run.mcap", "-o", d / "ds", "--mapping", d / "map.yaml",
                         "--report", d / "report.json")
    assert code == 0, err
    return d


def test_ros2_values_at_known_times(ros2_dataset):
    import tacodata.dataset as td

    ds = td.open(ros2_dataset / "ds")
    assert ds.fps == 10 and ds.num_episodes == 1 and ds.num_frames == 21     # 2 s at 10 fps, both ends
    g = T0 + np.arange(21) * (NS // 10)
    secs = (g - T0) / NS

    # state: the latest joint state at or before each grid time (30 Hz), fingers summed.
    jt = stamps(30.0, 2.0)
    want = np.array([joint_value((previous(jt, t) - T0) / NS) for t in g])
    want = np.concatenate([want[:, :7], want[:, 7:].sum(axis=1, keepdims=True)], axis=1)
    np.testing.assert_allclose(ds.column("observation.state"), want.astype(np.float32), rtol=0, atol=1e-6)
    assert ds.features["observation.state"]["names"] == ARM + ["gripper"]

    # tactile: mean of the 1 kHz samples within ±half a frame (±50 ms) of each grid time.
    ft = stamps(1000.0, 2.0)
    for side in (0, 1):
        want = []
        for t in g:
            inside = ft[(ft >= t - NS // 20) & (ft <= t + NS // 20)]
            want.append(np.mean([wrench_value((s - T0) / NS, side) for s in inside], axis=0))
        got = ds.column("observation.tactile")[:, 6 * side:6 * side + 6]
        np.testing.assert_allclose(got, np.array(want), rtol=0, atol=1e-5)
    # Inside the recording the window is symmetric, so a linear force comes back at the grid time.
    np.testing.assert_allclose(ds.column("observation.tactile")[1:-1, 2], 5.0 + 3.0 * secs[1:-1], atol=1e-5)
    assert ds.features["observation.tactile"]["names"][0] == "left.fx"

    # action: previous 20 Hz command.
    at = stamps(20.0, 2.0)
    want = np.array([action_value((previous(at, t) - T0) / NS) for t in g])
    np.testing.assert_allclose(ds.column("action"), want.astype(np.float32), atol=1e-7)

    # camera: nearest 24 Hz frame (no ties at these times); each frame is one grey level.
    frames = ds.frames(0)
    assert frames.shape == (21, 24, 32, 3)
    nearest = np.rint(secs * 24).astype(int)
    want = np.array([image_value(i) for i in nearest])
    assert np.abs(frames.reshape(21, -1).mean(axis=1) - want).max() < 6


def test_ros2_dataset_metadata_and_report(ros2_dataset):
    import tacodata.dataset as td
    from tests.conftest import load_lerobot

    ds = td.open(ros2_dataset / "ds")
    assert ds.tasks == ["insert the peg"]
    side = ds.episodes_sidecar.to_pylist()[0]
    assert (side["source"], side["outcome"], side["failure_onset"]) == ("rollout", "unknown", -1)
    assert ds.robot["robot"] == "fr3" and ds.robot["action_space"] == "delta_ee"
    assert ds.lineage["stage"] == "ingest"
    report = json.loads((ros2_dataset / "report.json").read_text())
    assert report == json.loads((ros2_dataset / "ds" / "meta" / "tacodata" / "ingest.json").read_text())
    streams = report["files"][0]["streams"]
    assert streams["tactile left"]["rate_hz"] == pytest.approx(1000, rel=1e-3)
    assert streams["camera front"]["rate_hz"] == pytest.approx(24, rel=1e-3)
    assert streams["state"]["messages"] == 61 and report["dropped_frames"] == 0
    lr = load_lerobot(ros2_dataset / "ds")      # lerobot's own loader reads what ingest wrote
    assert len(lr) == 21
    item = lr[5]
    np.testing.assert_allclose(item["observation.tactile"].numpy(), ds.column("observation.tactile")[5])


def test_raw_bgr_images_and_shuffled_joint_order(tmp_path):
    import tacodata.dataset as td
    from tacodata.io import ingest, load_mapping

    write_ros2(tmp_path / "raw.mcap", seconds=1.0, cam_hz=10.0, raw_image=True, shuffle_joint_state=True)
    m = load_mapping(write_mapping(tmp_path / "m.yaml", image_size=[12, 32]))
    ds, _ = ingest([tmp_path / "raw.mcap"], m, tmp_path / "ds")
    frames = td.open(tmp_path / "ds").frames(0)
    assert frames.shape == (11, 12, 32, 3)
    # bgr8 with B = 255 - v, G = v, R = v: red must come out high where blue is low.
    v = np.array([image_value(i) for i in range(11)])
    np.testing.assert_allclose(frames[:, :, :, 0].mean(axis=(1, 2)), v, atol=12)
    np.testing.assert_allclose(frames[:, :, :, 2].mean(axis=(1, 2)), 255 - v, atol=12)
    jt = stamps(100.0, 1.0)
    g = T0 + np.arange(11) * (NS // 10)
    want = np.array([joint_value((previous(jt, t) - T0) / NS)[:7] for t in g])
    np.testing.assert_allclose(ds.column("observation.state")[:, :7], want, atol=1e-6)


def test_marker_topic_splits_episodes(tmp_path):
    import tacodata.dataset as td
    from tacodata.io import ingest, load_mapping

    markers = [(0.0, "start"), (0.9, "end"),
               (1.0, json.dumps({"event": "start", "task": "wipe", "outcome": "failure", "source": "demo"}))]
    write_ros2(tmp_path / "two.mcap", seconds=2.0, markers=markers)
    m = load_mapping(write_mapping(tmp_path / "m.yaml", episodes={"topic": "/episode"}))
    ds, report = ingest([tmp_path / "two.mcap"], m, tmp_path / "ds")
    ds = td.open(tmp_path / "ds")
    assert ds.lengths.tolist() == [10, 11]           # [0, 0.9] and [1.0, 2.0] at 10 fps
    assert [ds.episode_task(0), ds.episode_task(1)] == ["insert the peg", "wipe"]
    side = ds.episodes_sidecar.to_pylist()
    assert [(r["source"], r["outcome"]) for r in side] == [("rollout", "unknown"), ("demo", "failure")]
    # The second episode's first frame is the state at t = 1.0 s.
    want = joint_value(1.0)[:7]
    np.testing.assert_allclose(ds.column("observation.state")[10, :7], want, atol=1e-6)
    assert report["episodes"] == 2


def test_episode_without_common_data_is_an_error(tmp_path):
    from tacodata.io import ingest, load_mapping

    write_ros2(tmp_path / "late.mcap", seconds=1.0, cam_gap=(0.0, 0.5), markers=[(0.0, "start"), (0.2, "end")])
    m = load_mapping(write_mapping(tmp_path / "m.yaml", episodes={"topic": "/episode"}))
    with pytest.raises(TacoError, match="camera front starts at"):
        ingest([tmp_path / "late.mcap"], m, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


def test_max_age_drops_stale_frames_and_reports_them(tmp_path):
    from tacodata.io import ingest, load_mapping

    write_ros2(tmp_path / "gap.mcap", seconds=2.0, cam_hz=30.0, cam_gap=(0.5, 1.2))
    m = load_mapping(write_mapping(tmp_path / "m.yaml", max_age_s=0.1))
    ds, report = ingest([tmp_path / "gap.mcap"], m, tmp_path / "ds")
    cam = np.array([t for t in stamps(30.0, 2.0) if not 0.5 <= (t - T0) / NS < 1.2])
    g = T0 + np.arange(21) * (NS // 10)
    stale = sum(1 for t in g if np.abs(cam - t).min() > 0.1 * NS)
    assert stale == 5                       # 0.6 … 1.0 s are > 100 ms from a frame (0.467 s, 1.2 s)
    assert ds.num_frames == 21 - stale
    ep = report["files"][0]["episodes"][0]
    assert ep["stale_by_stream"]["camera front"] == stale and ep["dropped_frames"] == stale


def test_non_monotonic_timestamps_are_sorted_and_reported(tmp_path):
    """Messages written out of time order (header stamps jumbled) are re-sorted, counted, or refused."""
    from mcap_ros2.writer import Writer

    from tacodata.io import ingest, load_mapping

    write_ros2(tmp_path / "base.mcap", seconds=1.0)
    path = tmp_path / "jumbled.mcap"
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(tmp_path / "base.mcap", "rb") as fh, open(path, "wb") as out:
        w = Writer(out)
        sch = {k: w.register_msgdef(k, v) for k, v in MSGDEFS.items()}
        rows = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
        rng = np.random.default_rng(1)
        swap = rng.permutation(len(rows))[:40]
        order = list(range(len(rows)))
        for a, b in zip(swap[::2], swap[1::2], strict=True):
            order[a], order[b] = order[b], order[a]
        for i in order:
            schema, channel, message, msg = rows[i]
            w.write_message(channel.topic, sch[schema.name], _as_dict(msg), log_time=message.log_time,
                            publish_time=message.log_time)
        w.finish()
    m = load_mapping(write_mapping(tmp_path / "m.yaml"))
    ds_sorted, rep = ingest([path], m, tmp_path / "a")
    ds_base, _ = ingest([tmp_path / "base.mcap"], m, tmp_path / "b")
    assert sum(s["out_of_order"] for s in rep["files"][0]["streams"].values()) > 0
    for col in ("observation.state", "observation.tactile", "action"):
        np.testing.assert_array_equal(ds_sorted.column(col), ds_base.column(col))
    strict = load_mapping(write_mapping(tmp_path / "s.yaml", strict_time=True))
    with pytest.raises(TacoError, match="backwards"):
        ingest([path], strict, tmp_path / "c")
    assert not (tmp_path / "c").exists()


def test_header_time_uses_message_stamps(tmp_path):
    """Transport delay in log times: time: header resamples on the sensors' own stamps."""
    from tacodata.io import ingest, load_mapping

    write_ros2(tmp_path / "clean.mcap", seconds=1.0, markers=None)
    write_ros2(tmp_path / "late.mcap", seconds=1.0, log_jitter_ns=30_000_000)
    log = load_mapping(write_mapping(tmp_path / "log.yaml"))
    hdr = load_mapping(write_mapping(tmp_path / "hdr.yaml", time="header",
                                     action={"topic": "/action", "field": "data", "time": "log"}))
    clean, _ = ingest([tmp_path / "clean.mcap"], log, tmp_path / "a")
    by_stamp, _ = ingest([tmp_path / "late.mcap"], hdr, tmp_path / "b")
    by_log, _ = ingest([tmp_path / "late.mcap"], log, tmp_path / "c")
    for col in ("observation.state", "observation.tactile"):
        np.testing.assert_array_equal(by_stamp.column(col), clean.column(col))
    frames = by_stamp.frames(0).astype(int)
    assert np.abs(frames - clean.frames(0).astype(int)).max() <= 2
    assert not np.array_equal(by_log.column("observation.tactile"), clean.column("observation.tactile"))
    # Float64MultiArray has no header: time: header must say so, not guess.
    with pytest.raises(TacoError, match="no header stamp"):
        ingest([tmp_path / "late.mcap"], load_mapping(write_mapping(tmp_path / "h2.yaml", time="header")),
               tmp_path / "d")


def _as_dict(msg):
    """A decoded ROS 2 message back to the dict form the writer takes."""
    if isinstance(msg, (bytes, str, int, float)):
        return msg
    if isinstance(msg, list):
        return [_as_dict(m) for m in msg]
    return {k: _as_dict(getattr(msg, k)) for k in msg.__slots__}


JSON_MAPPING = {
    "fps": 10, "image_size": [8, 32], "cameras": {"wrist": {"topic": "/cam"}},
    "state": {"topic": "/js", "joints": [f"j{i}" for i in range(7)]},
    "tactile": {"left": {"topic": "/ft/l", "field": "vals"}, "right": {"topic": "/ft/r", "field": "vals"}},
    "action": {"topic": "/act", "fields": ["cmd.x", "cmd.x", "cmd.x", "cmd.x", "cmd.x", "cmd.x", "cmd.g"]},
}


def write_json_recording(path: Path, left_fz=lambda k: 0.0) -> Path:
    """JSON channels only: foxglove.CompressedImage (base64 PNG), wrench lists, joints, a command."""
    import base64

    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        other = w.register_schema("custom", "jsonschema", b"{}")
        cam = w.register_channel("/cam", "json", sid)
        ft = {s: w.register_channel(f"/ft/{s}", "json", other) for s in ("l", "r")}
        js, act = w.register_channel("/js", "json", other), w.register_channel("/act", "json", other)
        for k in range(11):
            t = T0 + k * NS // 10
            ok, buf = cv2.imencode(".png", np.full((8, 32, 3), 10 * k, np.uint8))
            stamp = {"sec": t // NS, "nsec": t % NS}
            w.add_message(cam, t, json.dumps({"timestamp": stamp, "frame_id": "c", "format": "png",
                                              "data": base64.b64encode(buf.tobytes()).decode()}).encode(), t)
            for i, s in enumerate(("l", "r")):
                fz = left_fz(k) if s == "l" else 0.0
                w.add_message(ft[s], t, json.dumps({"vals": [k + i, 0, fz, 0, 0, -k]}).encode(), t)
            w.add_message(js, t, json.dumps({"name": [f"j{i}" for i in range(7)],
                                             "position": [k / 10 + i for i in range(7)]}).encode(), t)
            w.add_message(act, t, json.dumps({"cmd": {"x": k, "g": 1}}).encode(), t)
        w.finish()
    return path


def test_json_channels_and_foxglove_json_images(tmp_path):
    """JSON channels throughout: foxglove.CompressedImage (base64 PNG), JSON wrench/joints/action."""
    from tacodata.io import from_dict_mapping, ingest

    path = write_json_recording(tmp_path / "json.mcap")
    ds, _ = ingest([path], from_dict_mapping(JSON_MAPPING, tmp_path), tmp_path / "ds")
    assert ds.camera_keys == ["observation.images.wrist"]
    frames = ds.frames(0)
    np.testing.assert_allclose(frames.mean(axis=(1, 2, 3)), 10 * np.arange(11), atol=3)  # PNG is lossless
    np.testing.assert_array_equal(ds.column("observation.tactile")[:, 0], np.arange(11))
    np.testing.assert_array_equal(ds.column("observation.tactile")[:, 6], np.arange(11) + 1)
    np.testing.assert_allclose(ds.column("observation.state")[:, 3], np.arange(11) / 10 + 3, atol=1e-6)
    np.testing.assert_array_equal(ds.column("action")[:, 6], 1)
    assert ds.features["observation.state"]["shape"] == [7]


@pytest.mark.parametrize("value,words", [(float("nan"), "non-finite"), (float("inf"), "non-finite"),
                                         (1e300, "beyond float32")])
def test_non_finite_and_huge_values_are_refused(tmp_path, value, words):
    import yaml

    path = write_json_recording(tmp_path / "bad.mcap", left_fz=lambda k: value if k == 4 else 1.0)
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(JSON_MAPPING))
    code, _, err = cli("ingest", path, "-o", tmp_path / "o", "--mapping", tmp_path / "m.yaml")
    assert_error(code, err, "tactile left", "message 4", words)
    assert not (tmp_path / "o").exists()


# ---- bad input: one error line, exit 2, nothing written ------------------------------------------------
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    write_ros2(d / "ok.mcap", seconds=0.5, cam_hz=10, joint_hz=20, ft_hz=100, action_hz=10, size=(8, 32))
    # Without CRCs, flipped bytes get past the container and reach the message decoders.
    write_ros2(d / "nocrc.mcap", seconds=0.5, cam_hz=10, joint_hz=20, ft_hz=100, action_hz=10, size=(8, 32),
               crcs=False)
    write_mapping(d / "map.yaml", image_size=[8, 32])
    return d


@pytest.mark.parametrize("skip,words", [({"skip_topics": ["/ft/left"]}, ["/ft/left", "not in the file"]),
                                        ({"empty_topics": ["/action"]}, ["/action", "no messages"])])
def test_missing_and_empty_topics(tmp_path, small, skip, words):
    write_ros2(tmp_path / "bad.mcap", seconds=0.5, cam_hz=10, joint_hz=20, ft_hz=100, size=(8, 32), **skip)
    code, _, err = cli("ingest", tmp_path / "bad.mcap", "-o", tmp_path / "out", "--mapping", small / "map.yaml")
    assert_error(code, err, *words)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


def test_mapping_errors(tmp_path, small):
    bad = write_mapping(tmp_path / "bad.yaml", fps=0)
    code, _, err = cli("ingest", small / "ok.mcap", "-o", tmp_path / "o", "--mapping", bad)
    assert_error(code, err, "fps")
    few = write_mapping(tmp_path / "few.yaml", state={"topic": "/joint_states", "joints": ["a", "b"]})
    assert_error(*cli("ingest", small / "ok.mcap", "-o", tmp_path / "o", "--mapping", few)[::2], "state/joints")
    joints = [f"x{i}" for i in range(7)]
    wrong = write_mapping(tmp_path / "w.yaml", state={"topic": "/joint_states", "joints": joints})
    assert_error(*cli("ingest", small / "ok.mcap", "-o", tmp_path / "o", "--mapping", wrong)[::2], "x0")
    (tmp_path / "y.yaml").write_text("fps: [unclosed")
    assert_error(*cli("ingest", small / "ok.mcap", "-o", tmp_path / "o", "--mapping", tmp_path / "y.yaml")[::2],
                 "YAML")
    nofiles = write_mapping(tmp_path / "nf.yaml")
    assert_error(*cli("ingest", "-o", tmp_path / "o", "--mapping", nofiles)[::2], "no MCAP files")
    narrow = write_mapping(tmp_path / "n.yaml", image_size=[32, 16])
    assert_error(*cli("ingest", small / "ok.mcap", "-o", tmp_path / "o", "--mapping", narrow)[::2], "image_size")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("files", [["../escape.mcap"], ["/etc/passwd"], ["sub/../../x.mcap"]])
def test_mapping_paths_stay_inside_its_directory(tmp_path, small, files):
    (tmp_path / "maps").mkdir()
    m = write_mapping(tmp_path / "maps" / "m.yaml", files=files, image_size=[8, 32])
    code, _, err = cli("ingest", "-o", tmp_path / "o", "--mapping", m)
    assert_error(code, err, files[0])
    assert not (tmp_path / "o").exists()


def test_mapping_files_relative_to_mapping(tmp_path, small):
    import shutil

    (tmp_path / "rec").mkdir()
    shutil.copy(small / "ok.mcap", tmp_path / "rec" / "a.mcap")
    m = write_mapping(tmp_path / "rec" / "m.yaml", files=["a.mcap"], image_size=[8, 32])
    code, out, err = cli("ingest", "-o", tmp_path / "o", "--mapping", m, "--json")
    assert code == 0, err
    report = json.loads(out)
    assert report["frames"] == 6 and report["files"][0]["path"] == str(tmp_path / "rec" / "a.mcap")


def test_several_files_are_several_episodes(tmp_path, small):
    import tacodata.dataset as td

    write_ros2(tmp_path / "b.mcap", seconds=1.0, cam_hz=10, joint_hz=20, ft_hz=100, action_hz=10, size=(8, 32))
    code, out, err = cli("ingest", small / "ok.mcap", tmp_path / "b.mcap", "-o", tmp_path / "o", "--mapping",
                         small / "map.yaml", "--task", "wipe the table")
    assert code == 0, err
    ds = td.open(tmp_path / "o")
    assert ds.lengths.tolist() == [6, 11] and ds.tasks == ["wipe the table"]
    report = json.loads((tmp_path / "o" / "meta" / "tacodata" / "ingest.json").read_text())
    assert [Path(f["path"]).name for f in report["files"]] == ["ok.mcap", "b.mcap"]


def test_existing_output_and_not_mcap(tmp_path, small):
    (tmp_path / "exists").mkdir()
    code, _, err = cli("ingest", small / "ok.mcap", "-o", tmp_path / "exists", "--mapping", small / "map.yaml")
    assert_error(code, err, "already exists")
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    code, _, err = cli("ingest", tmp_path / "x.mcap", "-o", tmp_path / "o", "--mapping", small / "map.yaml")
    assert_error(code, err, "x.mcap", "not a readable MCAP")
    code, _, err = cli("ingest", tmp_path / "missing.mcap", "-o", tmp_path / "o", "--mapping", small / "map.yaml")
    assert_error(code, err, "not found")
    assert not (tmp_path / "o").exists()


def test_truncated_file_is_refused_or_salvaged(tmp_path):
    # Small chunks, so a cut keeps whole chunks before it.
    from tacodata.io import ingest, load_mapping

    path = write_ros2(tmp_path / "full.mcap", seconds=2.0, cam_hz=10, joint_hz=20, ft_hz=200, action_hz=10,
                         size=(8, 32), chunk_size=4096)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    m = write_mapping(tmp_path / "m.yaml", image_size=[8, 32])
    code, _, err = cli("ingest", cut, "-o", tmp_path / "o", "--mapping", m)
    assert_error(code, err, "cut.mcap", "--salvage")
    assert not (tmp_path / "o").exists()
    # With --salvage, what came before the cut survives and the report says so.
    ds, rep = ingest([cut], load_mapping(m), tmp_path / "o", salvage=True)
    assert rep["files"][0]["damaged"]
    assert 0 < ds.num_frames < 21


def test_subprocess_error_has_no_traceback(tmp_path, small):
    """The installed entry point, as a user runs it."""
    (tmp_path / "x.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 50)
    r = subprocess.run([sys.executable, "-m", "tacodata.cli", "ingest", str(tmp_path / "x.mcap"), "-o",
                        str(tmp_path / "o"), "--mapping", str(small / "map.yaml")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and r.stderr.startswith("error: ")
    assert not (tmp_path / "o").exists()


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzzed_files_never_give_a_traceback(tmp_path_factory, small, data):
    """Flipped bytes and cuts anywhere in a valid file: either a dataset or one error line."""
    raw = (small / data.draw(st.sampled_from(["ok.mcap", "nocrc.mcap"]), label="file")).read_bytes()
    buf = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 4), label="flips")):
        pos = data.draw(st.integers(0, len(buf) - 1), label="pos")
        buf[pos] ^= data.draw(st.integers(1, 255), label="xor")
    if data.draw(st.booleans(), label="cut"):
        buf = buf[: data.draw(st.integers(0, len(buf)), label="cut_at")]
    d = tmp_path_factory.mktemp("fuzz")
    (d / "f.mcap").write_bytes(bytes(buf))
    salvage = ["--salvage"] if data.draw(st.booleans(), label="salvage") else []
    code, _, err = cli("ingest", d / "f.mcap", "-o", d / "o", "--mapping", small / "map.yaml", *salvage)
    if code == 0:
        import tacodata.dataset as td

        assert td.open(d / "o").num_frames > 0
    else:
        assert_error(code, err)
        assert not (d / "o").exists() and not list(d.glob(".o.*"))


def test_joint_positions_by_name_in_every_layout():
    from types import SimpleNamespace

    from tacodata.io.mcap_read import joint_positions

    want = np.array([3.0, 1.0, 0.03])
    ros = SimpleNamespace(name=["b", "a", "f1", "f2"], position=[1.0, 3.0, 0.01, 0.02])
    as_json = {"name": ["b", "a", "f1", "f2"], "position": [1.0, 3.0, 0.01, 0.02]}
    foxglove = {"joints": [{"name": "f2", "position": 0.02}, {"name": "a", "position": 3.0},
                           {"name": "b", "position": 1.0}, {"name": "f1", "position": 0.01}]}
    for msg in (ros, as_json, foxglove):
        np.testing.assert_allclose(joint_positions(msg, ["a", "b"], ["f1", "f2"]), want)
    with pytest.raises(KeyError, match="c"):
        joint_positions(as_json, ["a", "c"], None)


def test_recipe_mappings_validate():
    from tacodata.io import load_mapping

    paths = sorted((Path(__file__).resolve().parents[1] / "recipes" / "mappings").glob("*.yaml"))
    assert len(paths) >= 2
    for path in paths:
        m = load_mapping(path)
        assert len(m.state_names) >= 7


# ---- resampling kernels: properties against brute force ------------------------------------------------
times_st = st.lists(st.integers(0, 10**9), min_size=1, max_size=40).map(lambda v: np.sort(np.array(v, np.int64)))
grid_st = st.lists(st.integers(-10**8, 11 * 10**8), min_size=1, max_size=20).map(lambda v: np.array(v, np.int64))


@settings(max_examples=150, deadline=None)
@given(ts=times_st, g=grid_st)
def test_pick_previous_and_nearest_match_brute_force(ts, g):
    from tacodata.io import resample as rs

    idx, age = rs.pick_previous(ts, g)
    for k, t in enumerate(g):
        before = ts[ts <= t]
        if len(before) == 0:
            assert age[k] == np.inf
        else:
            assert ts[idx[k]] == before.max() and age[k] == t - before.max()
    idx, age = rs.pick_nearest(ts, g)
    for k, t in enumerate(g):
        best = np.abs(ts - t).min()
        assert age[k] == best and abs(ts[idx[k]] - t) == best


@settings(max_examples=150, deadline=None)
@given(ts=times_st, g=grid_st, width=st.integers(1, 3 * 10**8), seed=st.integers(0, 2**16))
def test_window_mean_matches_brute_force(ts, g, width, seed):
    from tacodata.io import resample as rs

    vals = np.random.default_rng(seed).normal(size=(len(ts), 3))
    mean, count = rs.window_mean(ts, vals, g, width)
    half = width // 2
    for k, t in enumerate(g):
        inside = (ts >= t - half) & (ts <= t + half)
        assert count[k] == inside.sum()
        if inside.any():
            np.testing.assert_allclose(mean[k], vals[inside].mean(axis=0), atol=1e-9)
            if inside.sum() == 1:
                np.testing.assert_array_equal(mean[k], vals[inside][0])   # exact: round trips stay exact
        else:
            assert np.isnan(mean[k]).all()


@given(t0=st.integers(0, 10**18), seconds=st.integers(0, 100), fps=st.integers(1, 1000))
def test_grid_has_every_frame_and_matches_export_times(t0, seconds, fps):
    from tacodata.io import resample as rs

    n = seconds * fps + 1
    times = rs.frame_times(t0, n, fps)
    g = rs.grid(int(times[0]), int(times[-1]), fps)
    np.testing.assert_array_equal(g, times)             # exported frames come back one for one
    assert np.all(np.diff(g) > 0)


@settings(max_examples=60, deadline=None)
@given(vals=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=6, max_size=6),
       frame=st.text(max_size=12), sec=st.integers(0, 2**31 - 1), nsec=st.integers(0, 10**9 - 1))
def test_fast_wrench_decoder_matches_mcap_ros2(vals, frame, sec, nsec):
    """The WrenchStamped fast path gives what mcap_ros2's generic CDR decoder gives."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer

    from tacodata.io.mcap_read import _standard_wrench, decode_wrench_stamped_cdr

    buf = io.BytesIO()
    w = Writer(buf)
    schema = w.register_msgdef("geometry_msgs/msg/WrenchStamped", MSGDEFS["geometry_msgs/msg/WrenchStamped"])
    w.write_message("/ft", schema, {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame},
                                    "wrench": {"force": dict(zip("xyz", vals[:3], strict=True)),
                                               "torque": dict(zip("xyz", vals[3:], strict=True))}}, log_time=1)
    w.finish()
    buf.seek(0)
    (sch, ch, msg, ref), = make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
    assert _standard_wrench(sch)
    fast = decode_wrench_stamped_cdr(msg.data)
    assert fast["header"]["stamp"] == {"sec": ref.header.stamp.sec, "nanosec": ref.header.stamp.nanosec}
    assert fast["header"]["frame_id"] == ref.header.frame_id
    for q in ("force", "torque"):
        for a in "xyz":
            assert fast["wrench"][q][a] == getattr(getattr(ref.wrench, q), a)


def test_rerun_decodes_the_hand_registered_ros2_messages(small, tmp_path):
    """An independent ROS 2 decoder (Rerun's MCAP importer) reads the test recordings: the
    hand-written message definitions are real ROS 2 ones, not just self-consistent."""
    import shutil

    exe = Path(sys.executable).parent / "rerun"
    exe = str(exe) if exe.exists() else shutil.which("rerun")
    r = subprocess.run([exe, "mcap", "convert", str(small / "ok.mcap"), "-o", str(tmp_path / "r.rrd")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([exe, "rrd", "print", str(tmp_path / "r.rrd")], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stdout.splitlines() if "McapChannel" not in ln]
    assert any("- /camera/front -" in ln and "EncodedImage:blob" in ln and "6 rows" in ln for ln in lines)
    assert any("- /joint_states/position -" in ln and "Scalars:scalars" in ln for ln in lines)
    assert any("- /action -" in ln and "Scalars:scalars" in ln for ln in lines)

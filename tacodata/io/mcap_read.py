"""Reading MCAP files: messages of the mapped topics, decoded (ROS 2 CDR, JSON, Foxglove protobuf
images), with their times. Every failure of the file or a message becomes a TacoError."""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tacodata.errors import TacoError


@dataclass
class Stream:
    """The messages of one topic in file order: decoded objects and their times (ns)."""

    topic: str
    schema: str
    encoding: str
    times: list[int] = field(default_factory=list)
    msgs: list = field(default_factory=list)


@dataclass
class FileData:
    path: Path
    streams: dict[str, Stream]
    topics: dict[str, int]          # every topic seen and its message count
    damaged: str | None = None      # set when salvage kept what came before damage


# ---- decoding -------------------------------------------------------------------------------------
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated varint")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _proto_fields(buf: bytes) -> dict[int, object]:
    """The top-level fields of a protobuf message (last value wins), wire types 0, 1, 2, 5."""
    out: dict[int, object] = {}
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            out[num], i = _varint(buf, i)
        elif wire == 2:
            n, i = _varint(buf, i)
            if i + n > len(buf):
                raise ValueError("truncated field")
            out[num], i = buf[i:i + n], i + n
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            out[num], i = buf[i:i + size], i + size
        else:
            raise ValueError(f"unsupported wire type {wire}")
    return out


def decode_foxglove_image_proto(data: bytes) -> dict:
    """foxglove.CompressedImage (protobuf): timestamp=1, data=2, format=3, frame_id=4."""
    f = _proto_fields(data)
    ts = _proto_fields(f[1]) if isinstance(f.get(1), bytes) else {}
    return {"timestamp": {"sec": int(ts.get(1, 0)), "nsec": int(ts.get(2, 0))},
            "data": bytes(f.get(2, b"")), "format": bytes(f.get(3, b"")).decode(),
            "frame_id": bytes(f.get(4, b"")).decode()}


def decode_wrench_stamped_cdr(data: bytes) -> dict:
    """geometry_msgs/msg/WrenchStamped from CDR without the generic decoder (the 1 kHz streams
    dominate ingest time): stamp, frame_id, then six float64 aligned to 8 from the payload start."""
    import struct

    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError("not a CDR payload")
    e = "<" if data[1] == 1 else ">"
    body = memoryview(data)[4:]
    sec, nanosec, n = struct.unpack_from(e + "iII", body, 0)
    off = (12 + n + 7) & ~7
    if n == 0 or 12 + n > len(body) or off + 48 > len(body):
        raise ValueError("truncated WrenchStamped")
    v = struct.unpack_from(e + "6d", body, off)
    return {"header": {"stamp": {"sec": sec, "nanosec": nanosec},
                       "frame_id": bytes(body[12:12 + n - 1]).decode("utf-8", "replace")},
            "wrench": {"force": {"x": v[0], "y": v[1], "z": v[2]}, "torque": {"x": v[3], "y": v[4], "z": v[5]}}}


def _standard_wrench(schema) -> bool:
    """A WrenchStamped schema whose definition is the standard one (so the fast path applies)."""
    if schema is None or schema.name not in ("geometry_msgs/msg/WrenchStamped", "geometry_msgs/WrenchStamped"):
        return False
    text = schema.data.decode("utf-8", "replace").split("=" * 10)[0]
    lines = [ln.split("#")[0].strip() for ln in text.splitlines()]
    fields = [" ".join(ln.split()) for ln in lines if ln]
    return fields[:1] == ["std_msgs/Header header"] and fields[1:] in (["Wrench wrench"],
                                                                       ["geometry_msgs/Wrench wrench"])


class _Decoders:
    """One decoder per schema id: CDR through mcap_ros2, JSON, protobuf Foxglove images."""

    def __init__(self) -> None:
        from mcap_ros2.decoder import DecoderFactory

        self._ros = DecoderFactory()
        self._cache: dict[tuple[int, str], object] = {}

    def decoder(self, schema, channel):
        key = (schema.id if schema else 0, channel.message_encoding)
        if key in self._cache:
            return self._cache[key]
        enc = channel.message_encoding
        name = schema.name if schema else ""
        if enc == "cdr" and _standard_wrench(schema):
            fn = decode_wrench_stamped_cdr
        elif enc == "cdr":
            import contextlib

            # mcap_ros2's message-definition parser prints its complaints before raising.
            with contextlib.redirect_stderr(io.StringIO()):
                try:
                    fn = self._ros.decoder_for(enc, schema)
                except Exception as exc:  # noqa: BLE001 - a damaged definition raises anything
                    raise TacoError(f"topic {channel.topic}: schema {name!r} cannot be parsed "
                                    f"({type(exc).__name__}: {_short(exc)})") from None
        elif enc == "json":
            fn = json.loads
        elif enc == "protobuf" and name == "foxglove.CompressedImage":
            fn = decode_foxglove_image_proto
        else:
            fn = None
        if fn is None:
            raise TacoError(f"topic {channel.topic}: cannot decode message encoding {enc!r} "
                            f"with schema {name!r} (supported: ROS 2 cdr, json, protobuf foxglove.CompressedImage)")
        self._cache[key] = fn
        return fn


def get(obj, path: str):
    """``a.b.0.c`` into a decoded message: attributes (ROS), keys (JSON) or list indices."""
    cur = obj
    try:
        for part in path.split("."):
            if type(cur) is dict:
                cur = cur[part]
            elif type(cur) in (list, tuple):
                cur = cur[int(part)]
            else:
                cur = getattr(cur, part)
    except (AttributeError, ValueError, IndexError, TypeError):
        raise KeyError(path) from None
    return cur


def has(obj, path: str) -> bool:
    try:
        get(obj, path)
        return True
    except (KeyError, IndexError, TypeError):
        return False


def header_stamp(msg) -> int:
    """The message's own time in ns: ROS ``header.stamp`` or JSON/Foxglove ``timestamp``."""
    for path, nano in (("header.stamp", "nanosec"), ("timestamp", "nsec"), ("header.stamp", "nsec"),
                       ("timestamp", "nanosec")):
        if has(msg, f"{path}.sec") and has(msg, f"{path}.{nano}"):
            return int(get(msg, f"{path}.sec")) * 1_000_000_000 + int(get(msg, f"{path}.{nano}"))
    raise KeyError("header.stamp")


# ---- reading ----------------------------------------------------------------------------------------
def read_file(path: Path | str, topics: dict[str, str], *, salvage: bool = False) -> FileData:
    """Decode the messages of ``topics`` (topic → time source, ``log`` or ``header``) from one
    MCAP file, checking every CRC on the way.

    The whole data section is read linearly (a damaged index cannot hide damage). With
    ``salvage``, a file damaged part-way (e.g. truncated by a crash) keeps what came before.
    """
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    if not path.is_file():
        raise TacoError(f"{path}: MCAP file not found")
    streams: dict[str, Stream] = {}
    counts: dict[str, int] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders = _Decoders()
    damaged = None
    with path.open("rb") as fh:
        try:
            for record in StreamReader(fh, validate_crcs=True, record_size_limit=2**31).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                    continue
                if isinstance(record, Channel):
                    channels[record.id] = record
                    counts.setdefault(record.topic, 0)
                    continue
                if not isinstance(record, Message):
                    continue
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise ValueError(f"message on unknown channel id {record.channel_id}")
                schema = schemas.get(channel.schema_id) if channel.schema_id else None
                if channel.schema_id and schema is None:
                    raise ValueError(f"channel {channel.topic} refers to unknown schema id {channel.schema_id}")
                message = record
                topic = channel.topic
                counts[topic] = counts.get(topic, 0) + 1
                if topic not in topics:
                    continue
                st = streams.get(topic)
                if st is None:
                    st = streams[topic] = Stream(topic, schema.name if schema else "", channel.message_encoding)
                try:
                    decode = decoders.decoder(schema, channel)
                except TacoError as exc:
                    raise TacoError(f"{path}: {exc}") from None
                try:
                    msg = decode(message.data)
                    t = message.log_time if topics[topic] == "log" else header_stamp(msg)
                except TacoError:
                    raise
                except KeyError:
                    raise TacoError(f"{path}: topic {topic}: message {counts[topic] - 1} has no header stamp "
                                    f"(the mapping says time: header; set time: log on this stream)") from None
                except Exception as exc:  # noqa: BLE001 - any decoder failure is a damaged message
                    raise TacoError(f"{path}: topic {topic}: message {counts[topic] - 1} cannot be decoded "
                                    f"({type(exc).__name__}: {_short(exc)})") from None
                st.times.append(int(t))
                st.msgs.append(msg)
        except TacoError:
            raise
        except Exception as exc:  # noqa: BLE001 - the mcap parser raises many types on damaged bytes
            what = f"{type(exc).__name__}: {_short(exc)}"
            if not salvage or not any(counts.values()):
                raise TacoError(f"{path}: not a readable MCAP file ({what})"
                                + ("" if salvage else "; --salvage keeps the messages before the damage")) from None
            damaged = what
    return FileData(path, streams, counts, damaged)


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else "no detail")[:200]


# ---- per-kind extraction ----------------------------------------------------------------------------
def numbers(msg, fields: list[str] | None, field_: str | None, default: list[str], width: int) -> np.ndarray:
    """A fixed-width float vector from a message: ``fields`` (one path each), ``field`` (one list),
    or the ``default`` paths."""
    if field_ is not None:
        vals = list(get(msg, field_))
    else:
        vals = [get(msg, p) for p in (fields or default)]
    arr = np.asarray(vals, dtype=np.float64).reshape(-1)
    if arr.size != width:
        raise ValueError(f"expected {width} numbers, got {arr.size}")
    return arr


WRENCH_PATHS = {
    "ros": [f"wrench.{q}.{a}" for q in ("force", "torque") for a in "xyz"],
    "flat": [f"{q}.{a}" for q in ("force", "torque") for a in "xyz"],
}


def wrench_paths(msg) -> list[str]:
    return WRENCH_PATHS["ros"] if has(msg, "wrench.force.x") else WRENCH_PATHS["flat"]


def joint_positions(msg, joints: list[str], gripper: list[str] | None) -> np.ndarray:
    """Positions of ``joints`` by name (then the summed ``gripper`` fingers) from a JointState-like message."""
    if not has(msg, "name") and has(msg, "joints"):   # foxglove.JointStates: [{name, position, ...}]
        names = [str(get(j, "name")) for j in get(msg, "joints")]
        pos = [get(j, "position") for j in get(msg, "joints")]
    else:
        names = list(get(msg, "name"))
        pos = list(get(msg, "position"))
    if len(pos) != len(names):
        raise ValueError(f"{len(names)} names but {len(pos)} positions")
    index = {n: i for i, n in enumerate(names)}
    missing = [j for j in joints + (gripper or []) if j not in index]
    if missing:
        raise KeyError(f"joint(s) {', '.join(missing)} not among {names}")
    out = [pos[index[j]] for j in joints]
    if gripper:
        out.append(sum(pos[index[j]] for j in gripper))
    return np.asarray(out, dtype=np.float64)


def decode_image(msg, size: tuple[int, int]) -> np.ndarray:
    """A camera message → (H, W, 3) uint8 RGB at ``size``: JPEG/PNG (CompressedImage) or raw Image."""
    import cv2

    data = get(msg, "data")
    if isinstance(data, str):  # JSON carries bytes as base64
        data = base64.b64decode(data, validate=True)
    buf = np.frombuffer(bytes(data), np.uint8)
    if has(msg, "encoding") and has(msg, "width"):  # sensor_msgs/Image, foxglove.RawImage
        h, w, enc = int(get(msg, "height")), int(get(msg, "width")), str(get(msg, "encoding")).lower()
        channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
        if channels is None:
            raise ValueError(f"unsupported raw image encoding {enc!r}")
        step = int(get(msg, "step")) if has(msg, "step") and int(get(msg, "step")) else w * channels
        if step < w * channels or buf.size < step * h:
            raise ValueError(f"raw image data has {buf.size} bytes, {h}x{w} {enc} needs {step * h}")
        img = buf[:step * h].reshape(h, step)[:, :w * channels].reshape(h, w, channels)
        if enc in ("mono8", "8uc1"):
            img = np.repeat(img, 3, axis=2)
        elif enc.startswith("bgr"):
            img = img[..., 2::-1]
        else:
            img = img[..., :3]
    else:
        # Pillow rather than cv2.imdecode: libjpeg's warnings on damaged data would go straight to
        # stderr from C; Pillow raises instead.
        from PIL import Image

        with Image.open(io.BytesIO(bytes(data))) as im:
            im.load()
            img = np.asarray(im.convert("RGB"))
    h, w = size
    if img.shape[:2] != (h, w):
        img = cv2.resize(np.ascontiguousarray(img), (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img, dtype=np.uint8)


def marker_event(msg) -> dict:
    """A marker message → {"event": "start"|"end", ...}: std_msgs/String (plain or JSON text) or JSON."""
    if isinstance(msg, dict):
        value = msg
    else:
        text = str(get(msg, "data")).strip()
        try:
            value = json.loads(text) if text.startswith("{") else {"event": text}
        except json.JSONDecodeError:
            value = {"event": text}
    if not isinstance(value, dict):
        raise ValueError("marker must be an object")
    event = str(value.get("event", "")).lower()
    if event not in ("start", "end"):
        raise ValueError(f"marker event must be 'start' or 'end', got {value.get('event')!r}")
    return {**value, "event": event}

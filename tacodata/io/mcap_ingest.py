"""MCAP recordings → a new LeRobot v3.0 dataset (one file = one episode, or split by markers).

Everything is read, decoded, resampled and checked before the dataset writer runs, so a bad
file leaves no output; the writer itself stages and renames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.dataset.write import check_target
from tacodata.errors import TacoError
from tacodata.io import mcap_read as mr
from tacodata.io import resample as rs
from tacodata.io.mapping import Mapping

TACTILE_NAMES = [f"{side}.{axis}" for side in ("left", "right") for axis in ("fx", "fy", "fz", "tx", "ty", "tz")]
NS = rs.NS
MAX_EPISODE_S = 24 * 3600  # a longer episode means broken timestamps, not a recording


@dataclass
class Series:
    """One mapped stream, time-sorted: ``values`` (n, D) floats or a list of image messages."""

    name: str          # e.g. "camera front", "state", "tactile left"
    topic: str
    spec: dict
    times: np.ndarray
    values: object
    backwards: int
    method: str
    max_age_ns: float


def _streams_of(mapping: Mapping) -> list[tuple[str, str, dict, str]]:
    """(name, kind, spec, default method) of every mapped stream."""
    raw = mapping.raw
    out = [(f"camera {cam}", "image", spec, "nearest") for cam, spec in raw["cameras"].items()]
    out.append(("state", "state", raw["state"], "previous"))
    out += [(f"tactile {side}", "wrench", raw["tactile"][side], "mean") for side in ("left", "right")]
    out.append(("action", "action", raw["action"], "previous"))
    return out


def _extract(kind: str, spec: dict, msgs: list, where: str):
    """Decoded messages → (n, D) float64 (or the messages themselves for images)."""
    if kind == "image":
        return msgs
    rows = []
    default = mr.wrench_paths(msgs[0]) if kind == "wrench" and msgs else None
    for i, msg in enumerate(msgs):
        try:
            if kind == "state":
                rows.append(mr.joint_positions(msg, list(spec["joints"]), spec.get("gripper")))
            elif kind == "wrench":
                rows.append(mr.numbers(msg, spec.get("fields"), spec.get("field"), default, 6))
            else:
                rows.append(mr.numbers(msg, spec.get("fields"), spec.get("field"), ["action"], 7))
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
            detail = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
            raise TacoError(f"{where}: message {i}: {detail}"
                            + (" (set 'field' or 'fields' in the mapping)" if isinstance(exc, KeyError)
                               and kind in ("wrench", "action") else "")) from None
    arr = np.asarray(rows, np.float64).reshape(len(rows), -1)
    if not np.isfinite(arr).all():
        bad = int(np.argmax(~np.isfinite(arr).all(axis=1)))
        raise TacoError(f"{where}: message {bad} has a non-finite value")
    too_big = np.abs(arr) > np.finfo(np.float32).max
    if too_big.any():
        raise TacoError(f"{where}: message {int(np.argmax(too_big.any(axis=1)))} has a value beyond float32 range")
    return arr


def _series(data: mr.FileData, mapping: Mapping) -> list[Series]:
    out = []
    for name, kind, spec, default in _streams_of(mapping):
        topic = spec["topic"]
        where = f"{data.path}: {name} ({topic})"
        st = data.streams.get(topic)
        if st is None:
            seen = ", ".join(sorted(data.topics)) or "none"
            if data.topics.get(topic, 0) == 0 and topic in data.topics:
                raise TacoError(f"{where}: topic has no messages")
            raise TacoError(f"{where}: topic not in the file (topics: {seen})")
        times = np.asarray(st.times, np.int64)
        order, backwards = rs.sort_times(times)
        if backwards and mapping.raw.get("strict_time"):
            raise TacoError(f"{where}: timestamps go backwards {backwards} time(s) (strict_time is set)")
        msgs = [st.msgs[i] for i in order]
        out.append(Series(name, topic, spec, times[order], _extract(kind, spec, msgs, where), backwards,
                          spec.get("method", default), mapping.max_age_s(spec) * NS))
    return out


def _segments(data: mr.FileData, mapping: Mapping) -> list[dict]:
    """Episode windows [t_start, t_end] with marker fields; the whole file without markers."""
    spec = mapping.raw.get("episodes")
    if not spec:
        return [{"t_start": None, "t_end": None}]
    topic = spec["topic"]
    st = data.streams.get(topic)
    if st is None or not st.msgs:
        raise TacoError(f"{data.path}: episode marker topic {topic} has no messages")
    events = []
    for i, (t, msg) in enumerate(sorted(zip(st.times, st.msgs, strict=True), key=lambda p: p[0])):
        try:
            events.append((t, mr.marker_event(msg)))
        except (KeyError, ValueError, TypeError) as exc:
            raise TacoError(f"{data.path}: marker {topic} message {i}: {exc}") from None
    segs, open_ = [], None
    for t, ev in events:
        if ev["event"] == "start":
            if open_ is not None:
                segs.append({**open_, "t_end": t - 1})
            open_ = {**ev, "t_start": t}
        elif open_ is not None:
            segs.append({**open_, **{k: v for k, v in ev.items() if k != "event"}, "t_start": open_["t_start"],
                         "t_end": t})
            open_ = None
    if open_ is not None:
        segs.append({**open_, "t_end": None})
    if not segs:
        raise TacoError(f"{data.path}: marker topic {topic} has no 'start' event")
    return segs


def _pick(s: Series, g: np.ndarray, fps: int) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """(values on the grid or None for images, chosen indices, age in ns)."""
    if s.method == "mean":
        width = int(s.spec.get("window_s", 1.0 / fps) * NS)
        mean, count = rs.window_mean(s.times, s.values, g, width)
        idx, age = rs.pick_nearest(s.times, g)
        empty = count == 0
        mean[empty] = s.values[idx[empty]]    # no sample in the window: the nearest, if young enough
        age = np.where(empty, age, 0.0)
        return mean, idx, age
    idx, age = (rs.pick_previous if s.method == "previous" else rs.pick_nearest)(s.times, g)
    vals = None if isinstance(s.values, list) else s.values[idx]
    return vals, idx, age


def _episode(series: list[Series], seg: dict, mapping: Mapping, where: str) -> tuple[dict, dict]:
    """(columns, report) of one episode window."""
    fps = mapping.fps
    firsts = [int(s.times[0]) for s in series]
    lasts = [int(s.times[-1]) for s in series]
    t0 = max(firsts + ([seg["t_start"]] if seg.get("t_start") is not None else []))
    t1 = min(lasts + ([seg["t_end"]] if seg.get("t_end") is not None else []))
    if t1 < t0:
        late, early, base = series[int(np.argmax(firsts))], series[int(np.argmin(lasts))], min(firsts)
        span = (f"{late.name} starts at +{(late.times[0] - base) / NS:.3f} s, "
                f"{early.name} ends at +{(early.times[-1] - base) / NS:.3f} s")
        raise TacoError(f"{where}: no time span where every stream has data ({span}"
                        + (", within the episode markers)" if seg.get("t_start") is not None else ")"))
    if t1 - t0 > MAX_EPISODE_S * NS:
        raise TacoError(f"{where}: the episode would span {(t1 - t0) / NS / 3600:.1f} h; timestamps look wrong "
                        f"(or split the file with an episode marker topic)")
    g = rs.grid(t0, t1, fps)
    keep = np.ones(len(g), bool)
    dropped, picks = {}, {}
    for s in series:
        vals, idx, age = _pick(s, g, fps)
        stale = age > s.max_age_ns
        dropped[s.name] = int(np.count_nonzero(stale))
        keep &= ~stale
        picks[s.name] = (vals, idx)
    n = int(np.count_nonzero(keep))
    report = {"t_start_s": t0 / NS, "t_end_s": t1 / NS, "grid_frames": len(g), "frames": n,
              "dropped_frames": len(g) - n, "stale_by_stream": dropped}
    if n == 0:
        worst = max(dropped, key=dropped.get)
        raise TacoError(f"{where}: every one of {len(g)} grid frames is stale ({worst} is older than its "
                        f"max_age_s on {dropped[worst]}); raise max_age_s or check the topics")
    h, w = mapping.image_size
    cols: dict[str, np.ndarray] = {}
    tactile = {}
    for s in series:
        vals, idx = picks[s.name]
        if s.name.startswith("camera "):
            chosen = idx[keep]
            cache: dict[int, np.ndarray] = {}
            frames = np.empty((n, h, w, 3), np.uint8)
            for k, i in enumerate(chosen):
                i = int(i)
                if i not in cache:
                    try:
                        cache[i] = mr.decode_image(s.values[i], (h, w))
                    except Exception as exc:  # noqa: BLE001 - image decoders raise many types on bad data
                        raise TacoError(f"{where}: {s.name} ({s.topic}) message {i}: {_short(exc)}") from None
                frames[k] = cache[i]
            cols[f"observation.images.{s.name.split(' ', 1)[1]}"] = frames
        elif s.name.startswith("tactile "):
            tactile[s.name.split(" ", 1)[1]] = vals[keep]
        elif s.name == "state":
            cols["observation.state"] = vals[keep].astype(np.float32)
        else:
            cols["action"] = vals[keep].astype(np.float32)
    cols["observation.tactile"] = np.concatenate([tactile["left"], tactile["right"]], axis=1).astype(np.float32)
    return cols, report


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200] if text else 'no detail'}"


def features(mapping: Mapping) -> dict:
    h, w = mapping.image_size
    feats = {f"observation.images.{cam}": {"dtype": "video", "shape": [h, w, 3],
                                           "names": ["height", "width", "channels"]}
             for cam in mapping.raw["cameras"]}
    feats["observation.tactile"] = {"dtype": "float32", "shape": [12], "names": TACTILE_NAMES}
    feats["observation.state"] = {"dtype": "float32", "shape": [len(mapping.state_names)],
                                  "names": mapping.state_names}
    feats["action"] = {"dtype": "float32", "shape": [7], "names": mapping.action_names}
    return feats


def _stream_report(s: Series) -> dict:
    return {"topic": s.topic, "messages": len(s.times), "rate_hz": round(rs.rate_hz(s.times), 3),
            "method": s.method, "max_age_s": s.max_age_ns / NS, "out_of_order": s.backwards}


def read_episodes(path: Path, mapping: Mapping, *, salvage: bool = False, task: str | None = None):
    """(episodes, file report) of one MCAP file; nothing is written."""

    default_time = mapping.raw.get("time", "log")
    topics: dict[str, str] = {}
    for name, _, spec, _ in _streams_of(mapping):
        mode = spec.get("time", default_time)
        if topics.setdefault(spec["topic"], mode) != mode:
            raise TacoError(f"{mapping.path or 'mapping'}: {name}: topic {spec['topic']} is mapped twice "
                            "with different time sources")
    if mapping.raw.get("episodes"):
        topics.setdefault(mapping.raw["episodes"]["topic"], "log")
    data = mr.read_file(path, topics, salvage=salvage)
    series = _series(data, mapping)
    segs = _segments(data, mapping)
    episodes, reports = [], []
    for i, seg in enumerate(segs):
        where = f"{path}: episode {i}" if len(segs) > 1 else str(path)
        cols, rep = _episode(series, seg, mapping, where)
        side = {"source": seg.get("source") or mapping.raw.get("source", "rollout"),
                "outcome": seg.get("outcome") or mapping.raw.get("outcome", "unknown"),
                "failure_onset": -1, "keyframes": []}
        if side["source"] not in ("demo", "rollout") or side["outcome"] not in ("success", "failure", "unknown"):
            raise TacoError(f"{where}: marker source/outcome {side['source']!r}/{side['outcome']!r} is not "
                            "demo|rollout / success|failure|unknown")
        ep_task = task or seg.get("task") or mapping.raw.get("task", "unspecified task")
        episodes.append(td.Episode(columns=cols, task=str(ep_task), sidecar=side))
        reports.append({**rep, "task": str(ep_task), **side})
    unused = sorted(t for t in data.topics if t not in topics)
    return episodes, {"path": str(path), "damaged": data.damaged, "episodes": reports,
                      "streams": {s.name: _stream_report(s) for s in series}, "unused_topics": unused}


def ingest(files: list[Path | str], mapping: Mapping, out: Path | str, *, salvage: bool = False,
           task: str | None = None, on_progress: Callable[[str], None] | None = None):
    """Ingest ``files`` (or the mapping's ``files``) into a new dataset at ``out``.

    Returns (Dataset, report). The report (per-stream rates, dropped frames, out-of-order counts)
    is also stored as ``meta/tacodata/ingest.json``.
    """

    out = check_target(Path(out))
    paths = [Path(f) for f in files] or list(mapping.files)
    if not paths:
        raise TacoError("no MCAP files given (pass files or list them under 'files' in the mapping)")
    episodes, file_reports = [], []
    for path in paths:
        if on_progress:
            on_progress(f"reading {path.name}")
        eps, rep = read_episodes(path, mapping, salvage=salvage, task=task)
        episodes += eps
        file_reports.append(rep)
    report = {"fps": mapping.fps, "episodes": len(episodes), "frames": int(sum(e.length for e in episodes)),
              "dropped_frames": int(sum(r["dropped_frames"] for f in file_reports for r in f["episodes"])),
              "files": file_reports}
    params = {"files": [str(p) for p in paths], "mapping": str(mapping.path) if mapping.path else None,
              "fps": mapping.fps}
    if on_progress:
        on_progress(f"writing {len(episodes)} episode(s)")
    ds = td.append_episodes(None, episodes, out, stage="ingest", params=params, fps=mapping.fps,
                            features=features(mapping), robot_type=mapping.robot.get("robot"),
                            sidecars={"robot.json": mapping.robot, "ingest.json": report})
    return ds, report

"""Log tacodata datasets into a Rerun recording: video by reference, columns in bulk.

Video is never decoded or re-encoded: each mp4 file is logged once as an ``AssetVideo`` under
``/videos/...`` and every episode's camera entity carries ``VideoFrameReference`` rows pointing
into it at the episode's own frame timestamps (LeRobot v3.0 packs many episodes into one file,
so the references start at the episode's ``from_timestamp``). Scalars go in with one
``send_columns`` call per entity, on two timelines: ``frame`` (sequence) and ``time`` (seconds).

Entity layout (``P`` is ``/episode_<i>`` for real episodes, ``/anchor_<parent>_<frame>/candidate_<i>``
for imagined ones, and ``/anchor_<parent>_<frame>/real`` for a candidate's real context)::

    P/camera/<name>              VideoFrameReference into /videos/<camera>/<file>
    P/tactile/{left,right}/{force,torque}   3 scalars per frame (Fx Fy Fz / Tx Ty Tz)
    P/progress/target, P/progress/pred      CONTRACT columns progress, progress_pred
    P/progress/anchors, P/progress/failure_onset   markers (SeriesPoints)
    P/advantage                  the CFG-RL label y
    P/info                       task, source, outcome (and for a candidate its verdict) as Markdown
    P/events                     a text log: failure onset, anchors
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from tacodata.errors import TacoError

TACTILE = "observation.tactile"
# (entity suffix, columns of observation.tactile); CONTRACT §2 order: left F T, right F T.
TACTILE_GROUPS = (("left/force", slice(0, 3)), ("left/torque", slice(3, 6)),
                  ("right/force", slice(6, 9)), ("right/torque", slice(9, 12)))
XYZ_COLORS = {"left": [(230, 57, 70), (42, 157, 80), (38, 98, 217)],
              "right": [(244, 140, 120), (120, 200, 120), (110, 160, 240)]}
TARGET_COLOR, PRED_COLOR, ADV_COLOR = (120, 120, 120), (231, 111, 81), (42, 157, 143)
ANCHOR_COLOR, ONSET_COLOR = (255, 183, 3), (214, 40, 40)
KEPT_COLOR, REJECTED_COLOR = (42, 157, 80), (200, 60, 60)
FRAME, TIME = "frame", "time"


def camera_name(key: str) -> str:
    """``observation.images.front`` → ``front`` (safe as one entity path part)."""
    return safe(key.removeprefix("observation.images."))


def safe(part: str) -> str:
    """One entity path part: letters, digits, ``_`` and ``-`` only."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", part) or "_"


def episode_clip(path: Path, start: float, stop: float, fps: int) -> tuple[bytes, int]:
    """The packets of [start, stop) copied (not re-encoded) into a new in-memory mp4.

    The clip begins at the key frame at or before ``start``; returns (mp4 bytes, number of lead
    frames before ``start``). Decoding the clip gives exactly the frames the original gives.
    """
    import io

    import av

    half = 0.5 / fps
    buf = io.BytesIO()
    try:
        with av.open(str(path)) as src:
            stream = src.streams.video[0]
            tb = stream.time_base
            src.seek(int(max(0.0, start - half) / tb), stream=stream, backward=True, any_frame=False)
            with av.open(buf, "w", format="mp4") as dst:
                out = dst.add_stream_from_template(stream, opaque=True)  # remux: no encoder needed
                lead, kept = 0, 0
                for packet in src.demux(stream):
                    if packet.pts is None:  # the demuxer's final flush packet
                        continue
                    t = float(packet.pts * tb)
                    if t >= stop - half:
                        break
                    if kept == 0 and not packet.is_keyframe:
                        continue
                    lead += t < start - half
                    packet.stream = out
                    dst.mux(packet)
                    kept += 1
    except (av.FFmpegError, OSError) as exc:
        raise TacoError(f"{path}: cannot copy the frames {start:.3f}-{stop:.3f} s ({exc})") from None
    if kept == 0:
        raise TacoError(f"{path}: no frames between {start:.3f} s and {stop:.3f} s")
    return buf.getvalue(), lead


@dataclass
class VideoAssets:
    """The mp4 data of a recording, each piece logged once.

    A file whose episodes are all shown is logged whole, once, and its episodes reference it at
    their ``from_timestamp``. A file that also holds episodes not shown (LeRobot v3.0 packs
    hundreds into one file) is not copied whole: each shown episode gets a clip of its own
    packets, remuxed without re-encoding, so the recording stays about as big as the video shown.
    """

    rec: object
    shown: dict[Path, set[int]] = field(default_factory=dict)  # dataset root → episodes shown
    logged: dict[object, tuple[str, np.ndarray]] = field(default_factory=dict)
    bytes: int = 0

    def _log(self, key, entity: str, video, where: Path) -> tuple[str, np.ndarray]:
        if entity in {e for e, _ in self.logged.values()}:
            entity = f"{entity}_{len(self.logged)}"
        try:
            ts = np.asarray(video.read_frame_timestamps_nanos(), dtype=np.int64)
        except Exception as exc:  # rerun raises plain RuntimeError/ValueError for unreadable mp4s
            raise TacoError(f"{where}: not a readable mp4 video ({str(exc).splitlines()[0]})") from None
        self.rec.log(entity, video, static=True)
        self.logged[key] = (entity, ts)
        return self.logged[key]

    def _entity(self, ds, path: Path) -> str:
        rel = path.relative_to(ds.root).with_suffix("").parts[1:]
        return "/videos/" + "/".join(safe(p) for p in (ds.root.name, *rel))

    def _holds(self, ds, camera: str, episode: int) -> set[int]:
        """Episodes stored in the same mp4 file as ``episode``."""
        return set(ds.video_file_episodes(camera, episode))

    def episode(self, ds, camera: str, episode: int) -> tuple[str, np.ndarray]:
        """(asset entity, the episode's L frame timestamps in ns inside that asset)."""
        import rerun as rr

        path, start, stop = ds.video_file(camera, episode)
        if not path.is_file():
            raise TacoError(f"{path}: video file missing")
        length = int(ds.lengths[episode])
        half = int(0.5e9 / ds.fps)
        shown = self.shown.get(ds.root.resolve())
        if shown is None or self._holds(ds, camera, episode) <= shown:
            key = path.resolve()
            if key not in self.logged:
                self._log(key, self._entity(ds, path), rr.AssetVideo(path=path), path)
                self.bytes += path.stat().st_size
            entity, ts = self.logged[key]
            first = int(np.searchsorted(ts, int(round(start * 1e9)) - half))
        else:
            key = (path.resolve(), episode)
            if key not in self.logged:
                data, lead = episode_clip(path, start, stop, ds.fps)
                self._log(key, f"{self._entity(ds, path)}/episode_{episode}",
                          rr.AssetVideo(contents=data, media_type="video/mp4"), path)
                self.bytes += len(data)
            entity, ts = self.logged[key]
            first = len(ts) - length
        if first < 0 or first + length > len(ts):
            raise TacoError(f"{path}: episode {episode} needs {length} frames from {start:.3f} s, "
                            f"the video has {len(ts) - max(first, 0)}")
        return entity, ts[first:first + length]


def _times(frames: np.ndarray, fps: int) -> list:
    import rerun as rr

    return [rr.TimeColumn(FRAME, sequence=frames), rr.TimeColumn(TIME, duration=frames / float(fps))]


def _side_row(ds, episode: int) -> dict:
    return ds.episodes_sidecar.slice(episode, 1).to_pylist()[0]


def _optional(ds, name: str, episode: int) -> np.ndarray | None:
    if name not in ds.features:
        return None
    return np.asarray(ds.column(name)[ds.episode_slice(episode)], dtype=np.float64).reshape(-1)


def tactile_names(ds) -> list[str]:
    names = ds.features.get(TACTILE, {}).get("names")
    if isinstance(names, list) and len(names) == 12:
        return [str(n) for n in names]
    return [f"{s}.{a}" for s in ("left", "right") for a in ("fx", "fy", "fz", "tx", "ty", "tz")]


def log_episode(rec, ds, episode: int, prefix: str, assets: VideoAssets, *, offset: int = 0,
                anchors: pa.Table | None = None, extra_info: str = "", title: str | None = None) -> dict:
    """Log one episode under ``prefix``; frame i goes at ``frame = offset + i``.

    Returns what was logged ({"frames", "cameras", "series"}) for the blueprint.
    """
    import rerun as rr

    length = int(ds.lengths[episode])
    frames = offset + np.arange(length, dtype=np.int64)
    times = _times(frames, ds.fps)
    logged = {"frames": length, "cameras": [], "series": [], "progress": False, "advantage": False}

    for camera in ds.camera_keys:
        asset, ts = assets.episode(ds, camera, episode)
        entity = f"{prefix}/camera/{camera_name(camera)}"
        rec.log(entity, rr.VideoFrameReference.from_fields(video_reference=asset), static=True)
        rec.send_columns(entity, indexes=times, columns=rr.VideoFrameReference.columns_nanos(ts))
        logged["cameras"].append(entity)

    if TACTILE in ds.features:
        values = np.asarray(ds.column(TACTILE)[ds.episode_slice(episode)], dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != 12:
            raise TacoError(f"{ds.root}: {TACTILE} must have 12 values per frame, has shape {values.shape[1:]}")
        names = tactile_names(ds)
        for suffix, cols in TACTILE_GROUPS:
            entity = f"{prefix}/tactile/{suffix}"
            side = suffix.split("/")[0]
            rec.log(entity, rr.SeriesLines(names=names[cols], colors=XYZ_COLORS[side]), static=True)
            rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values[:, cols]))
            logged["series"].append(entity)

    side = _side_row(ds, episode)
    progress = _optional(ds, "progress", episode)
    pred = _optional(ds, "progress_pred", episode)
    for name, values, color in (("target", progress, TARGET_COLOR), ("pred", pred, PRED_COLOR)):
        if values is not None:
            entity = f"{prefix}/progress/{name}"
            label = "progress (target)" if name == "target" else "progress_pred"
            rec.log(entity, rr.SeriesLines(names=label, colors=color, widths=2.0), static=True)
            rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values))
            logged["progress"] = True

    advantage = _optional(ds, "advantage", episode)
    if advantage is not None:
        entity = f"{prefix}/advantage"
        rec.log(entity, rr.SeriesLines(names="advantage y", colors=ADV_COLOR, widths=2.0,
                                       interpolation_mode="StepAfter"), static=True)
        rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=advantage))
        logged["advantage"] = True

    # Markers: anchors and failure onset on the progress plot, and as text events.
    curve = pred if pred is not None else progress
    events: list[tuple[int, str, str]] = []
    onset = -1 if side.get("failure_onset") is None else int(side["failure_onset"])
    if 0 <= onset < length:
        entity = f"{prefix}/progress/failure_onset"
        rec.log(entity, rr.SeriesPoints(names="failure onset", colors=ONSET_COLOR, markers="cross",
                                        marker_sizes=8.0), static=True)
        value = float(curve[onset]) if curve is not None else 0.0
        rec.send_columns(entity, indexes=_times(np.array([offset + onset]), ds.fps),
                        columns=rr.Scalars.columns(scalars=[value]))
        events.append((onset, "WARN", f"failure onset at frame {onset}"))
        logged["progress"] = True
    if anchors is not None and anchors.num_rows:
        rows = anchors.filter(pa.compute.equal(anchors["episode_index"], episode)) if "episode_index" in \
            anchors.column_names else anchors.slice(0, 0)
        if rows.num_rows:
            at = np.asarray(rows["frame_index"].to_numpy(), dtype=np.int64)
            if ((at < 0) | (at >= length)).any():
                raise TacoError(f"{ds.sidecar_path('anchors')}: episode {episode} has an anchor "
                                f"outside its {length} frames")
            if "progress_pred" in rows.column_names:
                val = np.asarray(rows["progress_pred"].to_numpy(zero_copy_only=False), dtype=np.float64)
            else:
                val = curve[at] if curve is not None else np.zeros(len(at))
            order = np.argsort(at, kind="stable")
            entity = f"{prefix}/progress/anchors"
            rec.log(entity, rr.SeriesPoints(names="anchor", colors=ANCHOR_COLOR, markers="diamond",
                                            marker_sizes=8.0), static=True)
            rec.send_columns(entity, indexes=_times(offset + at[order], ds.fps),
                            columns=rr.Scalars.columns(scalars=val[order]))
            t_star = int(at.min())
            for a, v in zip(at[order], val[order], strict=True):
                star = " (t*, estimated failure onset)" if a == t_star else ""
                events.append((int(a), "INFO", f"anchor at frame {a}, progress_pred {v:.3f}{star}"))
            logged["progress"] = True
            logged["anchors"] = at[order].tolist()
    if events:
        events.sort()
        rec.send_columns(f"{prefix}/events",
                        indexes=_times(offset + np.array([e[0] for e in events]), ds.fps),
                        columns=rr.TextLog.columns(text=[e[2] for e in events], level=[e[1] for e in events]))
        logged["events"] = True

    lines = [f"**{title or prefix.strip('/')}**", ""]
    if extra_info:  # a candidate's verdict comes first: it is what the tab is for
        lines += [extra_info, ""]
    lines += [f"* **task**: {ds.episode_task(episode)}",
             f"* **source**: {side.get('source')}",
             f"* **outcome**: {side.get('outcome')}",
             f"* **frames**: {length} at {ds.fps} fps (episode {episode} of `{ds.root.name}`)"]
    if side.get("keyframes"):
        lines.append(f"* **keyframes**: {', '.join(map(str, side['keyframes']))}")
    if onset >= 0:
        lines.append(f"* **failure onset**: frame {onset}")
    t_star = side.get("estimated_onset")  # written by anchor
    if t_star is not None and t_star >= 0:
        lines.append(f"* **estimated onset t\\***: frame {t_star}")
    rec.log(f"{prefix}/info", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)
    return logged

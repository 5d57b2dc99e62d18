"""A dataset → one MCAP file that Foxglove and Rerun open.

Channels (times: episode after episode, one second apart, frames at exactly 1/fps):

- ``/camera/<name>``: ``foxglove.CompressedImage`` JPEG (protobuf, the encoding Rerun decodes).
- ``/tactile/left``, ``/tactile/right``: JSON ``{timestamp, frame_id, force{x,y,z}, torque{x,y,z}}``.
- ``/joint_states``: JSON ``{timestamp, name, position}`` (the ``observation.state`` names).
- ``/action``: JSON ``{timestamp, action[7], names}``.
- ``/tacodata/frame``: JSON ``{timestamp, episode_index, frame_index, <other per-frame columns>}``.
- ``/tacodata/episode``: JSON markers ``{event: start|end, episode_index, task, source, outcome}``,
  which ingest's ``episodes.topic`` splits on again.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.errors import TacoError
from tacodata.io.resample import NS, frame_times

GAP_NS = NS  # one second between episodes
SKIP = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def _schema(title: str, props: dict) -> bytes:
    return json.dumps({"title": title, "type": "object", "properties": props}).encode()


_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}}
_NUMS = {"type": "array", "items": {"type": "number"}}
SCHEMAS = {
    "wrench": ("tacodata.Wrench", {"timestamp": _TIME, "frame_id": {"type": "string"},
                                   "force": _VEC3, "torque": _VEC3}),
    "joints": ("tacodata.JointState", {"timestamp": _TIME, "name": {"type": "array", "items": {"type": "string"}},
                                       "position": _NUMS}),
    "action": ("tacodata.Action", {"timestamp": _TIME, "action": _NUMS,
                                   "names": {"type": "array", "items": {"type": "string"}}}),
    "frame": ("tacodata.Frame", {"timestamp": _TIME, "episode_index": {"type": "integer"},
                                 "frame_index": {"type": "integer"}}),
    "marker": ("tacodata.EpisodeMarker", {"event": {"enum": ["start", "end"]}, "episode_index": {"type": "integer"},
                                          "task": {"type": "string"}, "source": {"type": "string"},
                                          "outcome": {"type": "string"}}),
}


def _stamp(t: int) -> dict:
    return {"sec": int(t) // NS, "nsec": int(t) % NS}


def _wrench(t: int, side: str, v: np.ndarray) -> bytes:
    f, q = [float(x) for x in v[:3]], [float(x) for x in v[3:6]]
    return json.dumps({"timestamp": _stamp(t), "frame_id": f"{side}_fingertip",
                       "force": dict(zip("xyz", f, strict=True)), "torque": dict(zip("xyz", q, strict=True))}).encode()


def export_mcap(src, out: Path | str, *, jpeg_quality: int = 90,
                on_episode: Callable[[int], None] | None = None) -> Path:
    """Write dataset ``src`` (path or Dataset) to ``out`` (.mcap) via a temp file renamed on success."""
    import cv2
    from foxglove.messages import CompressedImage, Timestamp
    from mcap.writer import CompressionType, Writer

    ds = td.open(src) if not isinstance(src, td.Dataset) else src
    out = Path(out)
    if out.exists() or out.is_symlink():
        raise TacoError(f"{out}: already exists; pick a new path")
    if not 1 <= jpeg_quality <= 100:
        raise TacoError(f"jpeg quality must be in 1..100, got {jpeg_quality}")
    feats = ds.features
    tactile = ds.column("observation.tactile") if "observation.tactile" in feats else None
    if tactile is not None and tactile.shape[1:] != (12,):
        raise TacoError(f"{ds.root}: observation.tactile must have 12 values per frame, has {tactile.shape[1:]}")
    state = ds.column("observation.state") if "observation.state" in feats else None
    action = ds.column("action") if "action" in feats else None
    extra = [k for k, f in feats.items() if f["dtype"] not in ("video", "image", "string") and k not in SKIP
             and k not in ("observation.tactile", "observation.state", "action")]
    extra_cols = {k: ds.column(k) for k in extra}
    side = ds.episodes_sidecar.to_pylist()
    state_names = (feats.get("observation.state", {}).get("names") or
                   [f"state{i}" for i in range(state.shape[1])] if state is not None else [])
    action_names = feats.get("action", {}).get("names") or [f"a{i}" for i in range(7)]
    image_schema = CompressedImage.get_schema()

    with td.staged_file(out, overwrite=False) as tmp, tmp.open("wb") as fh:  # renamed into place when complete
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="tacodata")
        sids = {k: w.register_schema(name, "jsonschema", _schema(name, props))
                for k, (name, props) in SCHEMAS.items()}
        img_sid = w.register_schema(image_schema.name, image_schema.encoding, bytes(image_schema.data))

        def chan(topic, sid, enc="json"):
            return w.register_channel(topic, enc, sid)

        cams = {cam: chan(f"/camera/{cam.removeprefix('observation.images.')}", img_sid, "protobuf")
                for cam in ds.camera_keys}
        ch_marker, ch_frame = chan("/tacodata/episode", sids["marker"]), chan("/tacodata/frame", sids["frame"])
        ch_tac = ({s: chan(f"/tactile/{s}", sids["wrench"]) for s in ("left", "right")}
                  if tactile is not None else {})
        ch_state = chan("/joint_states", sids["joints"]) if state is not None else None
        ch_action = chan("/action", sids["action"]) if action is not None else None
        w.add_metadata("tacodata", {"fps": str(ds.fps), "robot": json.dumps(ds.robot or {}),
                                    "source_dataset": str(ds.root),
                                    "lineage_id": str((ds.lineage or {}).get("id", ""))})
        t_ep = 0
        for ep in range(ds.num_episodes):
            sl = ds.episode_slice(ep)
            n = sl.stop - sl.start
            times = frame_times(t_ep, n, ds.fps)
            meta = {"episode_index": ep, "task": ds.episode_task(ep), "source": side[ep]["source"],
                    "outcome": side[ep]["outcome"]}
            w.add_message(ch_marker, int(times[0]), json.dumps({"event": "start", **meta}).encode(),
                          int(times[0]))
            frames = {cam: ds.frames(ep, cam) for cam in ds.camera_keys}
            for k, t in enumerate(times):
                t = int(t)
                g = sl.start + k
                for cam, cid in cams.items():
                    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frames[cam][k][..., ::-1]),
                                           [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
                    msg = CompressedImage(timestamp=Timestamp(sec=t // NS, nsec=t % NS),
                                          frame_id=cam.removeprefix("observation.images."),
                                          data=buf.tobytes(), format="jpeg")
                    w.add_message(cid, t, msg.encode(), t)
                for i, s in enumerate(ch_tac):
                    w.add_message(ch_tac[s], t, _wrench(t, s, tactile[g, 6 * i:6 * i + 6]), t)
                if ch_state is not None:
                    w.add_message(ch_state, t, json.dumps({"timestamp": _stamp(t), "name": state_names,
                                                           "position": state[g].tolist()}).encode(), t)
                if ch_action is not None:
                    w.add_message(ch_action, t, json.dumps({"timestamp": _stamp(t), "action": action[g].tolist(),
                                                            "names": action_names}).encode(), t)
                row = {"timestamp": _stamp(t), "episode_index": ep, "frame_index": k}
                row.update({name: col[g].tolist() for name, col in extra_cols.items()})
                w.add_message(ch_frame, t, json.dumps(row).encode(), t)
            w.add_message(ch_marker, int(times[-1]), json.dumps({"event": "end", **meta}).encode(), int(times[-1]))
            t_ep = int(times[-1]) + GAP_NS
            if on_episode:
                on_episode(ep)
        w.finish()
    return out


EXPORTERS: dict[str, Callable] = {"mcap": export_mcap}


def export(src, fmt: str, out: Path | str, **kwargs):
    """Dispatch on ``fmt`` (``mcap``; more formats register in EXPORTERS)."""
    fn = EXPORTERS.get(fmt)
    if fn is None:
        raise TacoError(f"unknown export format {fmt!r} (known: {', '.join(sorted(EXPORTERS))})")
    return fn(src, out, **kwargs)

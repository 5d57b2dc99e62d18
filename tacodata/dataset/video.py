"""Encode frames straight from arrays and decode episode ranges, with PyAV.

lerobot's recording path writes a PNG per frame and encodes the PNGs afterwards; tacodata feeds
arrays to the encoder directly, with the codec settings the dataset declares in ``info.json``.
Frames get presentation times ``i / fps`` exactly, so an episode that starts at frame ``s`` of a
file has ``from_timestamp = s / fps``.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from tacodata._quiet import quiet_video_stack
from tacodata.errors import BadInput

# Canonical stream codec names (what PyAV reports when reading) → encoder names.
_ENCODERS = {"av1": "libsvtav1", "h264": "h264", "hevc": "hevc", "libsvtav1": "libsvtav1",
             "libaom-av1": "libaom-av1", "libx264": "h264"}
MIN_SVTAV1_WIDTH = 32
# lerobot 0.6.1's RGB encoder defaults for a new dataset.
DEFAULT_VIDEO_INFO = {"video.codec": "av1", "video.pix_fmt": "yuv420p", "video.g": 2,
                      "video.crf": 30, "video.preset": 12, "video.fast_decode": 0,
                      "video.video_backend": "pyav", "video.extra_options": {}}


def codec_settings(video_info: dict | None) -> tuple[str, str, dict[str, str]]:
    """(encoder, pix_fmt, options) from a video feature's ``info`` block.

    Mirrors lerobot's ``VideoEncoderConfig.get_codec_options`` for the software codecs, without
    importing lerobot (which imports torch).
    """
    info = {**DEFAULT_VIDEO_INFO, **{k: v for k, v in (video_info or {}).items() if v is not None}}
    codec = _ENCODERS.get(str(info["video.codec"]))
    if codec is None:
        raise BadInput(f"video codec {info['video.codec']!r} is not supported for writing")
    opts: dict[str, str] = {}
    if info.get("video.g") is not None:
        opts["g"] = str(info["video.g"])
    if info.get("video.crf") is not None:
        opts["crf"] = str(info["video.crf"])
    preset = info.get("video.preset")
    if codec == "libsvtav1":
        opts["preset"] = str(12 if preset is None else preset)
        opts["svtav1-params"] = f"fast-decode={max(0, min(2, int(info.get('video.fast_decode') or 0)))}"
    elif preset is not None:
        opts["preset"] = str(preset)
        if codec in ("h264", "hevc") and info.get("video.fast_decode"):
            opts["tune"] = "fastdecode"
    for k, v in (info.get("video.extra_options") or {}).items():
        opts.setdefault(k, str(v))
    return codec, str(info["video.pix_fmt"]), opts


class VideoWriter:
    """One mp4 file, fed episode after episode; tracks the frame count for exact offsets."""

    def __init__(self, path: Path, fps: int, width: int, height: int, video_info: dict | None):
        import av

        quiet_video_stack()
        av.logging.set_level(av.logging.ERROR)
        codec, pix_fmt, opts = codec_settings(video_info)
        if codec == "libsvtav1" and width < MIN_SVTAV1_WIDTH:
            # SVT-AV1 dies with SIGFPE (no Python exception) on frames 24 px wide or narrower.
            raise BadInput(f"video frames {width} px wide are too narrow for AV1 (at least {MIN_SVTAV1_WIDTH} px)")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.fps = fps
        self.frames = 0
        self.size = (height, width)
        self._container = av.open(str(path), "w")
        self._stream = self._container.add_stream(codec, rate=fps, options=opts)
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = pix_fmt
        self._stream.codec_context.time_base = Fraction(1, fps)
        self._time_base = Fraction(1, fps)
        self._av = av

    def write(self, frames: np.ndarray) -> tuple[float, float]:
        """Append (L, H, W, 3) uint8 frames; returns the episode's (from, to) timestamps."""
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise BadInput(f"video frames must be (L, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
        if tuple(frames.shape[1:3]) != self.size:
            raise BadInput(f"video frames are {frames.shape[1:3]}, the dataset's camera is {self.size}")
        start = self.frames
        for img in frames:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.frames
            frame.time_base = self._time_base
            self._container.mux(self._stream.encode(frame))
            self.frames += 1
        return start / self.fps, self.frames / self.fps

    def bytes_written(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        if self._container is not None:
            self._container.mux(self._stream.encode(None))
            self._container.close()
            self._container = None


def decode_range(path: Path, start_s: float, stop_s: float, fps: int) -> np.ndarray:
    """Frames with presentation time in [start_s, stop_s) as (L, H, W, 3) uint8 RGB."""
    import av

    quiet_video_stack()
    av.logging.set_level(av.logging.ERROR)
    half = 0.5 / fps
    out = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            container.seek(int(max(0.0, start_s - half) / stream.time_base), stream=stream,
                           backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base)
                if t < start_s - half:
                    continue
                if t >= stop_s - half:
                    break
                out.append(frame.to_ndarray(format="rgb24"))
    except (av.FFmpegError, OSError) as exc:
        raise BadInput(f"{path}: cannot decode video ({exc})") from None
    if not out:
        raise BadInput(f"{path}: no frames between {start_s:.4f}s and {stop_s:.4f}s")
    return np.stack(out)


def probe(path: Path) -> dict:
    """Stream facts in the keys lerobot writes into a video feature's ``info``."""
    import av

    quiet_video_stack()
    with av.open(str(path)) as container:
        s = container.streams.video[0]
        return {"video.height": s.height, "video.width": s.width,
                "video.codec": s.codec_context.codec.canonical_name, "video.pix_fmt": s.pix_fmt,
                "video.fps": int(s.base_rate or s.average_rate), "video.channels": 3,
                "has_audio": bool(container.streams.audio)}

"""Video files of a version: new mp4s encoded from arrays, kept ones hard-linked, mixed ones re-encoded.

Every writer starts a new file once the current one holds ``video_files_size_in_mb`` (info.json),
as lerobot does, and numbers files ``chunk-CCC/file-FFF`` through :func:`layout.next_file`.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa

from tacodata.dataset import layout
from tacodata.dataset.core import Dataset
from tacodata.dataset.staging import link_file

LOCATION = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")


def location_columns(camera: str, cols: dict[str, Iterable]) -> dict[str, pa.Array]:
    """``videos/<camera>/{chunk_index,file_index,from_timestamp,to_timestamp}`` episode columns."""
    return {f"videos/{camera}/{k}": pa.array(np.asarray(cols[k]), pa.float64() if "timestamp" in k else pa.int64())
            for k in LOCATION}


class RollingVideoWriter:
    """Episodes of one camera into consecutive new mp4 files from ``pos`` on."""

    def __init__(self, root: Path, info: dict, camera: str, pos: tuple[int, int], video_info: dict | None):
        self.root, self.info, self.camera, self.pos = root, info, camera, pos
        self.video_info = video_info
        self.limit = layout.file_limit_bytes(info, "video")
        self.writer = None

    def _open(self, width: int, height: int) -> None:
        from tacodata.dataset.video import VideoWriter

        path = self.root / layout.video_file(self.info, self.camera, *self.pos)
        self.writer = VideoWriter(path, int(self.info["fps"]), width, height, self.video_info)

    def write(self, frames: np.ndarray) -> tuple[int, int, float, float]:
        """Append one episode's (L, H, W, 3) frames; returns its (chunk, file, from, to)."""
        height, width = frames.shape[1:3] if frames.ndim == 4 else self.info["features"][self.camera]["shape"][:2]
        if self.writer is None:
            self._open(width, height)
        elif self.writer.frames and self.writer.bytes_written() >= self.limit:
            self.writer.close()
            self.pos = layout.next_file(*self.pos, layout.chunks_size(self.info))
            self._open(width, height)
        t0, t1 = self.writer.write(frames)
        return self.pos[0], self.pos[1], t0, t1

    @property
    def path(self) -> Path | None:
        return self.writer.path if self.writer is not None else None

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def __enter__(self) -> RollingVideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def encode_episodes(tmp: Path, info: dict, camera: str, episodes: Iterable[np.ndarray], pos: tuple[int, int],
                    video_info: dict | None) -> tuple[dict[str, list], Path | None]:
    """Encode episodes' frames of ``camera`` into new files from ``pos``; returns the location
    columns (lists) and the last file written."""
    cols: dict[str, list] = {k: [] for k in LOCATION}
    with RollingVideoWriter(tmp, info, camera, pos, video_info) as writer:
        for frames in episodes:
            for k, v in zip(LOCATION, writer.write(np.asarray(frames)), strict=True):
                cols[k].append(v)
    return cols, writer.path


def select_videos(src: Dataset, tmp: Path, info: dict, camera: str, keep: list[int]) -> dict[str, pa.Array]:
    """The kept episodes' video of ``camera``: files whose episodes are all kept are hard-linked,
    the kept episodes of a file that also holds dropped ones are re-encoded (with the declared
    codec settings, into new files after the last existing one). Returns the location columns of
    the kept episodes, in ``keep`` order."""
    from tacodata.dataset.video import decode_range

    full = src.episode_table
    chunk = full[f"videos/{camera}/chunk_index"].to_numpy()
    file = full[f"videos/{camera}/file_index"].to_numpy()
    kept = np.zeros(src.num_episodes, bool)
    kept[keep] = True
    new = {k: full[f"videos/{camera}/{k}"].to_numpy()[keep].copy() for k in LOCATION}
    last = (int(chunk.max()), int(file[chunk == chunk.max()].max()))
    pos = layout.next_file(*last, layout.chunks_size(info))
    with RollingVideoWriter(tmp, info, camera, pos, info["features"][camera].get("info")) as writer:
        for c, f in sorted(set(zip(chunk[kept].tolist(), file[kept].tolist(), strict=True))):
            in_file = (chunk == c) & (file == f)
            rel = layout.video_file(info, camera, c, f)
            if kept[in_file].all():
                link_file(src.root / rel, tmp / rel)
                continue
            for j, ep in enumerate(keep):
                if not in_file[ep]:
                    continue
                frames = decode_range(src.root / rel, float(new["from_timestamp"][j]), float(new["to_timestamp"][j]),
                                      src.fps)
                for k, v in zip(LOCATION, writer.write(frames), strict=True):
                    new[k][j] = v
    return location_columns(camera, new)


def relink_videos(ds: Dataset, tmp: Path, info: dict, camera: str, pos: tuple[int, int]
                  ) -> tuple[dict[str, pa.Array], tuple[int, int]]:
    """Hard-link every video file of ``ds`` for ``camera`` under new numbers from ``pos``;
    returns the episodes' chunk/file columns and the next free position."""
    et = ds.episode_table
    old = list(zip(et[f"videos/{camera}/chunk_index"].to_pylist(), et[f"videos/{camera}/file_index"].to_pylist(),
                   strict=True))
    mapping = {}
    for key in sorted(set(old)):
        mapping[key] = pos
        link_file(ds.root / layout.video_file(ds.info, camera, *key), tmp / layout.video_file(info, camera, *pos))
        pos = layout.next_file(*pos, layout.chunks_size(info))
    return {f"videos/{camera}/chunk_index": pa.array([mapping[k][0] for k in old], pa.int64()),
            f"videos/{camera}/file_index": pa.array([mapping[k][1] for k in old], pa.int64())}, pos

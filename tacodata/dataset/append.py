"""A new version with episodes appended from arrays (or a new dataset from arrays): the recorder's,
the simulator's and imagine's way of writing.

Video is encoded straight from the arrays into new mp4 files after the last existing one; data,
episode metadata and stats go into new files too, so the parent's files are all hard-linked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tacodata.dataset import layout, stats
from tacodata.dataset.core import Dataset
from tacodata.dataset.data_files import column_array, location_columns, numeric_features, set_columns, write_data_files
from tacodata.dataset.episode_meta import (
    after_last,
    finish,
    frame_ranges,
    image_stats_columns,
    order_episode_columns,
    set_totals,
    stats_columns,
    video_stats_json,
    write_episodes_meta,
)
from tacodata.dataset.layout import RESERVED, sidecar_rel
from tacodata.dataset.sidecar import rows_to_table, validate_episodes, write_sidecars
from tacodata.dataset.staging import check_target, link_tree, staged_dir
from tacodata.dataset.video_files import encode_episodes
from tacodata.dataset.video_files import location_columns as video_location_columns
from tacodata.errors import BadInput
from tacodata.stats import StageStats


@dataclass
class Episode:
    """One episode given as arrays: ``columns`` holds every feature of the dataset (videos as
    (L, H, W, 3) uint8), ``task`` the instruction, ``sidecar`` its episodes-sidecar fields."""

    columns: dict[str, np.ndarray]
    task: str
    sidecar: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return len(next(iter(self.columns.values())))


def new_info(fps: int, features: dict, robot_type: str | None) -> dict:
    """info.json of an empty dataset as lerobot 0.6.1 would create it."""
    feats = {}
    for name, feat in features.items():
        feat = {"dtype": feat["dtype"], "shape": list(feat["shape"]), "names": feat.get("names")}
        if feat["dtype"] == "video" and not feat["names"]:
            feat["names"] = ["height", "width", "channels"]
        feats[name] = feat
    for name in RESERVED:
        feats[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1], "names": None}
    return {
        "codebase_version": layout.CODEBASE_VERSION, "fps": int(fps), "features": feats,
        "total_episodes": 0, "total_frames": 0, "total_tasks": 0,
        "chunks_size": layout.DEFAULT_CHUNK_SIZE,
        "data_files_size_in_mb": layout.DEFAULT_DATA_FILE_SIZE_MB,
        "video_files_size_in_mb": layout.DEFAULT_VIDEO_FILE_SIZE_MB,
        "data_path": layout.DEFAULT_DATA_PATH,
        "video_path": layout.DEFAULT_VIDEO_PATH if any(f["dtype"] == "video" for f in feats.values()) else None,
        "robot_type": robot_type, "splits": {},
    }


def check_episode(ep: Episode, i: int, features: dict, allow_nonfinite: bool = False) -> None:
    """Every feature present, of the declared dtype and shape, the same length, finite."""
    user = [k for k in features if k not in RESERVED]
    missing = [k for k in user if k not in ep.columns]
    extra = [k for k in ep.columns if k not in features]
    if missing or extra:
        raise BadInput(f"episode {i}: missing {missing or 'nothing'}, unknown {extra or 'nothing'}")
    length = ep.length
    if length == 0:
        raise BadInput(f"episode {i}: no frames")
    for name in user:
        feat, arr = features[name], np.asarray(ep.columns[name])
        if len(arr) != length:
            raise BadInput(f"episode {i}: {name} has {len(arr)} frames, others have {length}")
        want = tuple(feat["shape"])
        if feat["dtype"] == "video":
            if arr.dtype != np.uint8 or arr.shape[1:] != want:
                raise BadInput(f"episode {i}: {name} must be (L, {', '.join(map(str, want))}) uint8, "
                               f"got {arr.shape} {arr.dtype}")
            continue
        got = arr.shape[1:] or (1,)
        if got != want or arr.dtype != np.dtype(feat["dtype"]):
            raise BadInput(f"episode {i}: {name} must be {feat['dtype']} with shape {list(want)} "
                           f"per frame, got {arr.dtype} {list(got)}")
        if not allow_nonfinite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = int(np.argmax(~np.isfinite(arr.reshape(length, -1)).all(axis=1)))
            raise BadInput(f"episode {i}: {name} has a non-finite value at frame {bad}")


def _frame_columns(episodes: list[Episode], info: dict, tasks: list[str], base_ep: int, base_frame: int
                   ) -> dict[str, np.ndarray]:
    """Every numeric column of the new episodes, lerobot's own ones included (extends ``tasks``)."""
    task_idx = []
    for ep in episodes:
        if ep.task not in tasks:
            tasks.append(ep.task)
        task_idx.append(tasks.index(ep.task))
    lengths = np.array([ep.length for ep in episodes], dtype=np.int64)
    frame_index = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])
    cols = {name: np.concatenate([np.asarray(ep.columns[name]) for ep in episodes])
            for name in numeric_features(info["features"]) if name not in RESERVED}
    cols["timestamp"] = (frame_index / info["fps"]).astype(np.float32)
    cols["frame_index"] = frame_index
    cols["episode_index"] = np.repeat(np.arange(base_ep, base_ep + len(episodes), dtype=np.int64), lengths)
    cols["index"] = np.arange(base_frame, base_frame + int(lengths.sum()), dtype=np.int64)
    cols["task_index"] = np.repeat(np.array(task_idx, dtype=np.int64), lengths)
    return cols


def append_episodes(src: Dataset | None, episodes: list[Episode], out: Path | str, *, stage: str,
                    params: dict | None = None, fps: int | None = None,
                    features: dict | None = None, robot_type: str | None = None,
                    video_info: dict | None = None, allow_nonfinite: bool = False,
                    sidecars: dict[str, pa.Table | dict] | None = None,
                    parents: list[Dataset] | None = None, stage_stats: StageStats | None = None) -> Dataset:
    """A new version: ``src`` (or a new, empty dataset from ``fps``/``features``) plus
    ``episodes``, video encoded straight from the arrays into new mp4 files.

    ``video_info`` sets the encoder for a new dataset (lerobot's defaults otherwise); an
    existing dataset's declared codec settings are always used. Non-finite float values are
    refused unless ``allow_nonfinite`` (generated candidates, which filter then rejects).
    ``parents`` names the versions a new dataset derives from (default: ``src``), for lineage.
    """
    from tacodata.dataset.video import DEFAULT_VIDEO_INFO, probe

    out = check_target(out, [src] if src is not None else [])
    if not episodes:
        raise BadInput("no episodes to append")
    if src is None:
        if fps is None or features is None:
            raise BadInput("a new dataset needs fps and features")
        info = new_info(fps, features, robot_type)
    else:
        info = layout.copy_info(src.info)
    feats = info["features"]
    for i, ep in enumerate(episodes):
        check_episode(ep, i, feats, allow_nonfinite)
    cams = layout.video_keys(info)
    numeric = numeric_features(feats)
    base_ep, base_frame = (src.num_episodes, src.num_frames) if src else (0, 0)
    tasks = list(src.tasks) if src else []
    lengths = np.array([ep.length for ep in episodes], dtype=np.int64)
    new_cols = _frame_columns(episodes, info, tasks, base_ep, base_frame)
    order = [k for k in numeric if k not in RESERVED] + list(RESERVED)
    if src is not None:  # same column order as the existing data files
        existing = pq.read_schema(src.data_files[0]).names
        order = [c for c in existing if c in order] + [c for c in order if c not in existing]
    table = pa.table({name: column_array(new_cols[name], feats[name]) for name in order})

    # Where the new files go: after the last existing file of each kind.
    if src is not None:
        et = src.episode_table
        data_pos, meta_pos = after_last(et, "data", info), after_last(et, "meta/episodes", info)
        video_pos = {c: after_last(et, f"videos/{c}", info) for c in cams}
    else:
        data_pos, meta_pos, video_pos = (0, 0), (0, 0), {c: (0, 0) for c in cams}

    with staged_dir(out) as tmp:
        if src is not None:
            link_tree(src.root, tmp, skip=[layout.INFO, layout.STATS, layout.TASKS, sidecar_rel("episodes"),
                                           *map(sidecar_rel, sidecars or {})])
        cols = {"episode_index": pa.array(range(base_ep, base_ep + len(episodes)), pa.int64()),
                "tasks": pa.array([[ep.task] for ep in episodes], pa.list_(pa.string())),
                "length": pa.array(lengths, pa.int64()),
                **location_columns(*write_data_files(tmp, table, lengths, info, data_pos)),
                **frame_ranges(lengths, base_frame)}

        # Video: encode straight from arrays into new files.
        stat_cols, video_stats = {}, {}
        for cam in cams:
            cinfo = feats[cam].get("info") or {**DEFAULT_VIDEO_INFO, **(video_info or {})}
            where, last = encode_episodes(tmp, info, cam, (ep.columns[cam] for ep in episodes), video_pos[cam], cinfo)
            cols.update(video_location_columns(cam, where))
            if "info" not in feats[cam]:
                feats[cam]["info"] = {**probe(last), **{k: v for k, v in cinfo.items() if k != "video.codec"},
                                      "is_depth_map": False}
            video_stats[cam] = [stats.image_stats(np.asarray(ep.columns[cam])) for ep in episodes]
            stat_cols.update(image_stats_columns(cam, video_stats[cam]))

        # Episode metadata with stats, in a new meta/episodes file.
        for name in numeric:
            stat_cols.update(stats_columns(name, stats.segment_stats(new_cols[name], lengths)))
        new_ep = order_episode_columns(set_columns(pa.table(cols), stat_cols))
        if src is not None:
            new_ep = new_ep.cast(pa.schema([src.episode_table.schema.field(c) if c in src.episode_table.column_names
                                            else new_ep.schema.field(c) for c in new_ep.column_names]))
        write_episodes_meta(tmp, new_ep, meta_pos)

        # Global stats: exact for numeric features, aggregated per-episode stats for video.
        all_stats = {name: stats.to_json(stats.global_stats(np.concatenate([src.column(name), new_cols[name]])
                                                            if src else new_cols[name])) for name in numeric}
        all_stats.update(video_stats_json(info, src.episode_table if src else new_ep.slice(0, 0), video_stats))
        layout.write_tasks(tmp, tasks)

        # Episodes sidecar: the parent's rows plus the new ones.
        old_rows = src.episodes_sidecar.to_pylist() if src is not None else []
        new_rows = [{**ep.sidecar, "episode_index": base_ep + i} for i, ep in enumerate(episodes)]
        write_sidecars(tmp, {"episodes": validate_episodes(rows_to_table(old_rows + new_rows), base_ep + len(episodes),
                                                           "episodes sidecar"), **(sidecars or {})})
        set_totals(info, base_ep + len(episodes), base_frame + int(lengths.sum()), len(tasks))
        finish(tmp, info, all_stats, stage, params or {}, parents if parents is not None else ([src] if src else []),
               stage_stats)
    return Dataset(out)

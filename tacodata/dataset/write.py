"""Writing new dataset versions (CONTRACT §3): columns added or replaced, episodes appended
from arrays, subsets of episodes.

Every writer builds the new version in a staging directory beside the target and renames it
into place only when it is complete; the input is only read, and files a version does not change
are hard-linked (copied where hard links are impossible).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tacodata.dataset import layout, stats
from tacodata.dataset.core import Dataset
from tacodata.dataset.layout import RESERVED, SIDECAR_DIR, STAT_NAMES
from tacodata.dataset.lineage import LINEAGE, content_id, write_lineage
from tacodata.dataset.sidecar import rows_to_table, validate_episodes
from tacodata.dataset.staging import check_target, link_file, link_tree
from tacodata.dataset.staging import staged_dir as staging
from tacodata.errors import BadInput, NothingKept

MB = 1024 * 1024


# ---- shared pieces ----------------------------------------------------------------------------
def feature_for(values: np.ndarray, names: list[str] | None = None) -> dict:
    """The info.json feature of a per-frame column given as (N,) or (N, D) array."""
    arr = np.asarray(values)
    if arr.dtype == np.float64:
        raise BadInput("columns must be float32, int64 or bool arrays (got float64)")
    shape = [1] if arr.ndim == 1 else list(arr.shape[1:])
    if len(shape) != 1:
        raise BadInput(f"columns must be (N,) or (N, D); got {arr.shape}")
    return {"dtype": str(arr.dtype), "shape": shape, "names": names}


def column_array(values: np.ndarray, feature: dict) -> pa.Array:
    """A numpy column → arrow, fixed-size lists for vectors, without per-row Python."""
    arr = np.ascontiguousarray(values, dtype=np.dtype(feature["dtype"]))
    if tuple(feature["shape"]) == (1,):
        return pa.array(arr.reshape(-1))
    width = int(feature["shape"][0])
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), width)


def hf_metadata(features: dict, column_names: list[str], existing: bytes | None) -> bytes:
    """The ``huggingface`` schema metadata lerobot writes, kept in step with the columns."""
    old = {}
    if existing:
        with contextlib.suppress(ValueError):
            old = json.loads(existing).get("info", {}).get("features", {})
    feats = {}
    for name in column_names:
        if name in features and features[name]["dtype"] not in ("video",):
            try:
                feats[name] = layout.hf_feature(features[name])
            except ValueError:
                feats[name] = old.get(name)
        elif name in old:
            feats[name] = old[name]
    return json.dumps({"info": {"features": feats}}).encode()


def write_episode_row_groups(table: pa.Table, path: Path, features: dict) -> None:
    """Parquet with one row group per episode (as lerobot writes), snappy-compressed."""
    meta = hf_metadata(features, table.column_names, (table.schema.metadata or {}).get(b"huggingface"))
    table = table.replace_schema_metadata({b"huggingface": meta})
    path.parent.mkdir(parents=True, exist_ok=True)
    ep = table["episode_index"].to_numpy()
    cuts = np.flatnonzero(np.diff(ep)) + 1
    bounds = np.concatenate([[0], cuts, [len(ep)]])
    # Dictionary encoding only pays for low-cardinality columns; on float vectors it costs 4x the
    # write time for nothing.
    dict_cols = [f.name for f in table.schema if pa.types.is_integer(f.type) or pa.types.is_string(f.type)]
    with pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=dict_cols) as writer:
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            writer.write_table(table.slice(int(a), int(b - a)), row_group_size=int(b - a))


def write_data_files(tmp: Path, table: pa.Table, lengths: np.ndarray, info: dict,
                     start: tuple[int, int]) -> tuple[list[int], list[int]]:
    """Write episodes' rows (consecutive, of ``lengths``) as data files from ``start`` on, a new
    file whenever the declared size would be exceeded; returns each episode's (chunk, file)."""
    limit = float(info.get("data_files_size_in_mb") or layout.DEFAULT_DATA_FILE_SIZE_MB) * MB
    chunks_size = int(info.get("chunks_size") or layout.DEFAULT_CHUNK_SIZE)
    per_row = max(1.0, table.nbytes / max(1, table.num_rows))
    chunks, files, pos, start_row, acc = [], [], start, 0, 0
    for n in lengths:
        if acc and (acc + n) * per_row > limit:
            write_episode_row_groups(table.slice(start_row, acc), tmp / layout.data_file(info, *pos), info["features"])
            pos, start_row, acc = layout.next_file(*pos, chunks_size), start_row + acc, 0
        chunks.append(pos[0])
        files.append(pos[1])
        acc += int(n)
    write_episode_row_groups(table.slice(start_row, acc), tmp / layout.data_file(info, *pos), info["features"])
    return chunks, files


def stats_columns(name: str, per_ep: dict[str, np.ndarray]) -> dict[str, pa.Array]:
    """``stats/<name>/<stat>`` columns (lists of doubles; count as list of int64)."""
    out = {}
    for stat in STAT_NAMES:
        v = np.asarray(per_ep[stat])
        typ = pa.int64() if stat == "count" else pa.float64()
        flat = v.reshape(len(v), -1)
        arr = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1).astype(
            np.int64 if stat == "count" else np.float64), typ), flat.shape[1])
        out[f"stats/{name}/{stat}"] = arr.cast(pa.list_(typ))
    return out


def image_stats_columns(name: str, per_ep: list[dict[str, np.ndarray]]) -> dict[str, pa.Array]:
    """Image/video stats columns: nested lists (C, 1, 1), as lerobot stores them."""
    out = {}
    for stat in STAT_NAMES:
        vals = [np.asarray(s[stat]).tolist() for s in per_ep]
        if stat == "count":
            out[f"stats/{name}/{stat}"] = pa.array(vals, pa.list_(pa.int64()))
        else:
            out[f"stats/{name}/{stat}"] = pa.array(vals, pa.list_(pa.list_(pa.list_(pa.float64()))))
    return out


def set_columns(table: pa.Table, columns: dict[str, pa.Array]) -> pa.Table:
    for name, arr in columns.items():
        if name in table.column_names:
            table = table.set_column(table.column_names.index(name), name, arr)
        else:
            table = table.append_column(name, arr)
    return table


def episode_stats_from_table(table: pa.Table, name: str) -> list[dict[str, np.ndarray]]:
    """Per-episode stats of one feature read back from meta/episodes columns."""
    out = []
    cols = {s: table[f"stats/{name}/{s}"].to_pylist() for s in STAT_NAMES}
    for i in range(table.num_rows):
        out.append({s: np.asarray(cols[s][i]) for s in STAT_NAMES})
    return out


def write_episodes_meta(root: Path, table: pa.Table, start: tuple[int, int] = (0, 0),
                        chunks_size: int = layout.DEFAULT_CHUNK_SIZE) -> None:
    """meta/episodes rows into one new file at ``start`` (its chunk/file columns set to match)."""
    n = table.num_rows
    chunk, file = start
    table = set_columns(table, {
        "meta/episodes/chunk_index": pa.array(np.full(n, chunk, np.int64)),
        "meta/episodes/file_index": pa.array(np.full(n, file, np.int64)),
    })
    path = root / layout.episodes_file(chunk, file)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def order_episode_columns(table: pa.Table) -> pa.Table:
    """Columns in lerobot's order: identity, data, videos, stats, then meta/episodes."""
    names = table.column_names
    head = [c for c in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                        "dataset_from_index", "dataset_to_index") if c in names]
    videos = [c for c in names if c.startswith("videos/")]
    statcols = [c for c in names if c.startswith("stats/")]
    tail = [c for c in ("meta/episodes/chunk_index", "meta/episodes/file_index") if c in names]
    rest = [c for c in names if c not in head + videos + statcols + tail]
    return table.select(head + videos + statcols + rest + tail)


def write_episode_meta_and_stats(tmp: Path, info: dict, episodes: pa.Table, columns: dict[str, np.ndarray],
                                 lengths: np.ndarray, tasks: list[str]) -> dict:
    """For a version whose episodes are all rewritten: exact stats of the numeric ``columns``
    (per episode into the episode rows, globally returned for stats.json), video stats
    aggregated from the rows' per-episode ones, one meta/episodes file, tasks.parquet, and the
    totals in ``info``. Returns the stats.json document."""
    glob, per = exact_stats(columns, lengths)
    stat_cols = {}
    for name in columns:
        stat_cols.update(stats_columns(name, per[name]))
    et = order_episode_columns(set_columns(episodes, stat_cols))
    write_episodes_meta(tmp, et, (0, 0), int(info.get("chunks_size") or layout.DEFAULT_CHUNK_SIZE))
    all_stats = dict(glob)
    for cam in layout.video_keys(info):
        all_stats[cam] = stats.to_json(stats.aggregate(episode_stats_from_table(et, cam)))
    layout.write_tasks(tmp, tasks)
    info.update(total_episodes=et.num_rows, total_frames=int(np.sum(lengths)), total_tasks=len(tasks))
    return all_stats


def finish(tmp: Path, info: dict, all_stats: dict, stage: str, params: dict,
           parents: list[Dataset]) -> None:
    info = dict(info)
    info["splits"] = {"train": f"0:{info['total_episodes']}"}
    layout.write_json(tmp / layout.INFO, info)
    layout.write_json(tmp / layout.STATS, all_stats)
    finish_lineage(tmp, stage, params, parents)


def finish_lineage(tmp: Path, stage: str, params: dict, parents: list[Dataset]) -> None:
    # A parent without lineage (e.g. recorded by lerobot) is identified by its content hash.
    lineage_parents = [((p.lineage or {}).get("id") or content_id(p.root), p.root.resolve()) for p in parents]
    write_lineage(tmp, stage, params, lineage_parents)


def write_sidecars(tmp: Path, sidecars: dict[str, pa.Table | dict] | None) -> None:
    for name, value in (sidecars or {}).items():
        path = tmp / SIDECAR_DIR / (name if "." in name else f"{name}.parquet")
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            path.unlink()  # a hard link to the parent's file: replace, never write through
        if isinstance(value, pa.Table):
            pq.write_table(value, path)
        else:
            layout.write_json(path, value)


def numeric_features(features: dict) -> list[str]:
    return [k for k, f in features.items() if f["dtype"] not in ("video", "image", "string")]


def exact_stats(columns: dict[str, np.ndarray], lengths: np.ndarray) -> tuple[dict, dict]:
    """(stats.json entries, per-episode stats) computed from whole columns."""
    glob, per = {}, {}
    for name, values in columns.items():
        glob[name] = stats.to_json(stats.global_stats(values))
        per[name] = stats.segment_stats(values, lengths)
    return glob, per


# ---- 1. new version with added or replaced columns ---------------------------------------------
def with_columns(src: Dataset, columns: dict[str, np.ndarray], out: Path | str, *, stage: str,
                 params: dict | None = None, names: dict[str, list[str]] | None = None,
                 sidecars: dict[str, pa.Table | dict] | None = None) -> Dataset:
    """A new version of ``src`` with per-frame ``columns`` (global index order) added or replaced.

    Rewrites only data/ parquet, info.json, stats.json and the meta/episodes stats of those
    columns; everything else (videos included) is hard-linked.
    """
    out = check_target(Path(out))
    n = src.num_frames
    feats = {}
    for name, values in columns.items():
        if name in RESERVED or src.features.get(name, {}).get("dtype") in ("video", "image"):
            raise BadInput(f"column {name!r} cannot be replaced")
        if "/" in name:
            raise BadInput(f"column name {name!r} must not contain '/'")
        if len(values) != n:
            raise BadInput(f"column {name!r} has {len(values)} values; {src.root} has {n} frames")
        feats[name] = feature_for(values, (names or {}).get(name))
    data_cols = {name: column_array(values, feats[name]) for name, values in columns.items()}
    info = json.loads(json.dumps(src.info))
    info["features"].update(feats)
    glob, per = exact_stats(columns, src.lengths)

    replaced_sidecars = [f"{SIDECAR_DIR}/{k if '.' in k else k + '.parquet'}" for k in (sidecars or {})]
    if not columns:  # only sidecars change: every other file is linked
        with staging(out) as tmp:
            link_tree(src.root, tmp, skip=[LINEAGE, *replaced_sidecars])
            write_sidecars(tmp, sidecars)
            finish_lineage(tmp, stage, params or {}, [src])
        return Dataset(out)

    with staging(out) as tmp:
        link_tree(src.root, tmp, skip=["data", layout.INFO, layout.STATS, layout.EPISODES_DIR, LINEAGE,
                                       *replaced_sidecars])
        for path in src.data_files:
            table = layout.read_parquet(path)
            rows = table["index"].to_numpy()
            new = {name: arr.take(pa.array(rows)) for name, arr in data_cols.items()}
            table = set_columns(table, new)
            write_episode_row_groups(table, tmp / path.relative_to(src.root), info["features"])
        # Episode metadata: same files, new stats columns for the written features.
        ep_table = src.episode_table
        stat_cols = {}
        for name in columns:
            stat_cols.update(stats_columns(name, per[name]))
        ep_table = order_episode_columns(set_columns(ep_table, stat_cols))
        files = sorted(set(zip(ep_table["meta/episodes/chunk_index"].to_pylist(),
                               ep_table["meta/episodes/file_index"].to_pylist(), strict=True)))
        chunk_col = ep_table["meta/episodes/chunk_index"].to_numpy()
        file_col = ep_table["meta/episodes/file_index"].to_numpy()
        for chunk, file in files:
            mask = (chunk_col == chunk) & (file_col == file)
            part = ep_table.filter(pa.array(mask))
            path = tmp / layout.episodes_file(chunk, file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(part, path)
        all_stats = layout.read_json(src.root / layout.STATS) if (src.root / layout.STATS).is_file() else {}
        all_stats.update(glob)
        write_sidecars(tmp, sidecars)
        finish(tmp, info, all_stats, stage, params or {}, [src])
    return Dataset(out)


# ---- 2. new version with episodes appended from arrays -------------------------------------------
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


def _check_episode(ep: Episode, i: int, features: dict, allow_nonfinite: bool = False) -> None:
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
        if feat["dtype"] == "video":
            want = tuple(feat["shape"])
            if arr.dtype != np.uint8 or arr.shape[1:] != want:
                raise BadInput(f"episode {i}: {name} must be (L, {', '.join(map(str, want))}) uint8, "
                                f"got {arr.shape} {arr.dtype}")
            continue
        want = tuple(feat["shape"])
        got = arr.shape[1:] or (1,)
        if got != want or arr.dtype != np.dtype(feat["dtype"]):
            raise BadInput(f"episode {i}: {name} must be {feat['dtype']} with shape {list(want)} "
                            f"per frame, got {arr.dtype} {list(got)}")
        if not allow_nonfinite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = int(np.argmax(~np.isfinite(arr.reshape(length, -1)).all(axis=1)))
            raise BadInput(f"episode {i}: {name} has a non-finite value at frame {bad}")


def append_episodes(src: Dataset | None, episodes: list[Episode], out: Path | str, *, stage: str,
                    params: dict | None = None, fps: int | None = None,
                    features: dict | None = None, robot_type: str | None = None,
                    video_info: dict | None = None, allow_nonfinite: bool = False,
                    sidecars: dict[str, pa.Table | dict] | None = None,
                    parents: list[Dataset] | None = None) -> Dataset:
    """A new version: ``src`` (or a new, empty dataset from ``fps``/``features``) plus
    ``episodes``, video encoded straight from the arrays into new mp4 files.

    ``video_info`` sets the encoder for a new dataset (lerobot's defaults otherwise); an
    existing dataset's declared codec settings are always used. Non-finite float values are
    refused unless ``allow_nonfinite`` (generated candidates, which filter then rejects).
    ``parents`` names the versions a new dataset derives from (default: ``src``), for lineage.
    """
    from tacodata.dataset.video import DEFAULT_VIDEO_INFO, VideoWriter, probe

    out = check_target(Path(out))
    if not episodes:
        raise BadInput("no episodes to append")
    if src is None:
        if fps is None or features is None:
            raise BadInput("a new dataset needs fps and features")
        info = new_info(fps, features, robot_type)
    else:
        info = json.loads(json.dumps(src.info))
    feats = info["features"]
    for i, ep in enumerate(episodes):
        _check_episode(ep, i, feats, allow_nonfinite)
    cams = layout.video_keys(info)
    numeric = numeric_features(feats)
    user_numeric = [k for k in numeric if k not in RESERVED]
    base_ep = src.num_episodes if src else 0
    base_frame = src.num_frames if src else 0
    tasks = list(src.tasks) if src else []
    lengths = np.array([ep.length for ep in episodes], dtype=np.int64)
    chunks_size = int(info.get("chunks_size") or layout.DEFAULT_CHUNK_SIZE)

    # Per-frame table of the new episodes.
    task_idx = []
    for ep in episodes:
        if ep.task not in tasks:
            tasks.append(ep.task)
        task_idx.append(tasks.index(ep.task))
    n_new = int(lengths.sum())
    frame_index = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])
    new_cols = {name: np.concatenate([np.asarray(ep.columns[name]) for ep in episodes]) for name in user_numeric}
    new_cols["timestamp"] = (frame_index / info["fps"]).astype(np.float32)
    new_cols["frame_index"] = frame_index
    new_cols["episode_index"] = np.repeat(np.arange(base_ep, base_ep + len(episodes), dtype=np.int64), lengths)
    new_cols["index"] = np.arange(base_frame, base_frame + n_new, dtype=np.int64)
    new_cols["task_index"] = np.repeat(np.array(task_idx, dtype=np.int64), lengths)
    order = user_numeric + list(RESERVED)
    if src is not None:  # same column order as the existing data files
        existing = pq.read_schema(src.data_files[0]).names
        order = [c for c in existing if c in order] + [c for c in order if c not in existing]
    table = pa.table({name: column_array(new_cols[name], feats[name]) for name in order})

    # Where the new files go: after the last existing file of each kind.
    if src is not None:
        et = src.episode_table
        def after_last(prefix: str) -> tuple[int, int]:
            pairs = zip(et[f"{prefix}/chunk_index"].to_pylist(), et[f"{prefix}/file_index"].to_pylist(), strict=True)
            return layout.next_file(*max(pairs), chunks_size)

        data_pos, meta_pos = after_last("data"), after_last("meta/episodes")
        video_pos = {c: after_last(f"videos/{c}") for c in cams}
    else:
        data_pos, meta_pos, video_pos = (0, 0), (0, 0), {c: (0, 0) for c in cams}

    ep_rows: dict[str, list] = {"episode_index": list(range(base_ep, base_ep + len(episodes))),
                                "tasks": [[ep.task] for ep in episodes], "length": lengths.tolist()}
    starts = base_frame + np.concatenate([[0], np.cumsum(lengths)[:-1]])
    ep_rows["dataset_from_index"] = starts.tolist()
    ep_rows["dataset_to_index"] = (starts + lengths).tolist()

    with staging(out) as tmp:
        if src is not None:
            link_tree(src.root, tmp, skip=[layout.INFO, layout.STATS, layout.TASKS, LINEAGE,
                                           f"{SIDECAR_DIR}/episodes.parquet",
                                           *[f"{SIDECAR_DIR}/{k if '.' in k else k + '.parquet'}"
                                             for k in (sidecars or {})]])
        ep_rows["data/chunk_index"], ep_rows["data/file_index"] = write_data_files(tmp, table, lengths, info, data_pos)

        # Video: encode straight from arrays into new files.
        video_stats: dict[str, list] = {c: [] for c in cams}
        vlimit = float(info.get("video_files_size_in_mb") or layout.DEFAULT_VIDEO_FILE_SIZE_MB) * MB
        for cam in cams:
            cinfo = feats[cam].get("info") or {**DEFAULT_VIDEO_INFO, **(video_info or {})}
            h, w = feats[cam]["shape"][:2]
            cols: dict[str, list] = {k: [] for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")}
            vpos = video_pos[cam]
            writer = VideoWriter(tmp / layout.video_file(info, cam, *vpos), info["fps"], w, h, cinfo)
            try:
                for ep in episodes:
                    if writer.frames and writer.bytes_written() >= vlimit:
                        writer.close()
                        vpos = layout.next_file(*vpos, chunks_size)
                        writer = VideoWriter(tmp / layout.video_file(info, cam, *vpos), info["fps"], w, h, cinfo)
                    frames = np.asarray(ep.columns[cam])
                    t0, t1 = writer.write(frames)
                    for k, v in zip(cols, (vpos[0], vpos[1], t0, t1), strict=True):
                        cols[k].append(v)
                    video_stats[cam].append(stats.image_stats(frames))
            finally:
                writer.close()
            if "info" not in feats[cam]:
                feats[cam]["info"] = {**probe(writer.path), **{k: v for k, v in cinfo.items() if k != "video.codec"},
                                      "is_depth_map": False}
            for k, v in cols.items():
                ep_rows[f"videos/{cam}/{k}"] = v

        # Episode metadata with stats, in a new meta/episodes file.
        new_ep = pa.table({
            "episode_index": pa.array(ep_rows["episode_index"], pa.int64()),
            "tasks": pa.array(ep_rows["tasks"], pa.list_(pa.string())),
            "length": pa.array(ep_rows["length"], pa.int64()),
            "data/chunk_index": pa.array(ep_rows["data/chunk_index"], pa.int64()),
            "data/file_index": pa.array(ep_rows["data/file_index"], pa.int64()),
            "dataset_from_index": pa.array(ep_rows["dataset_from_index"], pa.int64()),
            "dataset_to_index": pa.array(ep_rows["dataset_to_index"], pa.int64()),
            **{f"videos/{c}/{k}": pa.array(ep_rows[f"videos/{c}/{k}"],
                                           pa.float64() if "timestamp" in k else pa.int64())
               for c in cams for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")},
        })
        stat_cols = {}
        for cam in cams:
            stat_cols.update(image_stats_columns(cam, video_stats[cam]))
        for name in numeric:
            stat_cols.update(stats_columns(name, stats.segment_stats(new_cols[name], lengths)))
        new_ep = order_episode_columns(set_columns(new_ep, stat_cols))
        if src is not None:
            new_ep = new_ep.cast(pa.schema([src.episode_table.schema.field(c) if c in src.episode_table.column_names
                                            else new_ep.schema.field(c) for c in new_ep.column_names]))
        write_episodes_meta(tmp, new_ep, meta_pos, chunks_size)

        # Global stats: exact for numeric features, aggregated per-episode stats for video.
        all_cols = {name: (np.concatenate([src.column(name), new_cols[name]]) if src else new_cols[name])
                    for name in numeric}
        all_stats = {name: stats.to_json(stats.global_stats(v)) for name, v in all_cols.items()}
        for cam in cams:
            old = episode_stats_from_table(src.episode_table, cam) if src else []
            all_stats[cam] = stats.to_json(stats.aggregate(old + video_stats[cam]))
        layout.write_tasks(tmp, tasks)

        # Episodes sidecar: the parent's rows plus the new ones.
        old_rows = src.episodes_sidecar.to_pylist() if src is not None else []
        new_rows = [{**ep.sidecar, "episode_index": base_ep + i} for i, ep in enumerate(episodes)]
        side = {"episodes": validate_episodes(rows_to_table(old_rows + new_rows), base_ep + len(episodes),
                                              "episodes sidecar")}
        side.update(sidecars or {})
        write_sidecars(tmp, side)

        info["total_episodes"] = base_ep + len(episodes)
        info["total_frames"] = base_frame + n_new
        info["total_tasks"] = len(tasks)
        finish(tmp, info, all_stats, stage, params or {}, parents if parents is not None else ([src] if src else []))
    return Dataset(out)


# ---- 3. new version holding a subset of episodes ---------------------------------------------
def select_episodes(src: Dataset, keep: Iterable[int], out: Path | str, *, stage: str,
                    params: dict | None = None,
                    sidecars: dict[str, pa.Table | dict] | None = None) -> Dataset:
    """A new version with only the episodes in ``keep`` (renumbered 0..K-1 in their order).

    Video files whose episodes are all kept are hard-linked; a file that also holds dropped
    episodes has its kept episodes re-encoded (with the dataset's codec settings) into a new file.
    Sidecar tables with an ``episode_index`` column are filtered and renumbered the same way.
    """
    from tacodata.dataset.video import VideoWriter, decode_range

    out = check_target(Path(out))
    keep = sorted(set(int(k) for k in keep))
    if not keep:
        raise NothingKept("no episodes selected")
    bad = [k for k in keep if not 0 <= k < src.num_episodes]
    if bad:
        raise BadInput(f"{src.root}: no episode {bad[0]} (dataset has {src.num_episodes})")
    info = json.loads(json.dumps(src.info))
    feats = info["features"]
    cams = layout.video_keys(info)
    chunks_size = int(info.get("chunks_size") or layout.DEFAULT_CHUNK_SIZE)
    remap = np.full(src.num_episodes, -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    lengths = src.lengths[keep]
    et = src.episode_table.take(pa.array(keep))

    # Tasks: only those still used, in their old order.
    used = np.unique(src.column("task_index")[remap[src.frame_episode()] >= 0]).tolist()
    task_map = np.full(len(src.tasks), -1, dtype=np.int64)
    task_map[used] = np.arange(len(used))
    tasks = [src.tasks[i] for i in used]

    with staging(out) as tmp:
        link_tree(src.root, tmp, skip=["data", "videos", layout.INFO, layout.STATS, layout.TASKS,
                                       layout.EPISODES_DIR, LINEAGE, SIDECAR_DIR])
        for path in (src.root / SIDECAR_DIR).glob("*") if (src.root / SIDECAR_DIR).is_dir() else []:
            if path.name == "lineage.json" or path.is_dir():
                continue
            if path.suffix == ".parquet":
                table = layout.read_parquet(path)
                if "episode_index" in table.column_names:
                    idx = table["episode_index"].to_numpy()
                    ok = (idx >= 0) & (idx < src.num_episodes)
                    ok[ok] &= remap[idx[ok]] >= 0
                    table = table.filter(pa.array(ok))
                    table = set_columns(table, {"episode_index": pa.array(remap[idx[ok]])})
                    write_sidecars(tmp, {path.name: table})
                    continue
            link_file(path, tmp / SIDECAR_DIR / path.name)

        # Data: filter rows, renumber episode_index, index and task_index.
        frame_ep = src.frame_episode()
        mask = remap[frame_ep] >= 0
        tables = []
        for path in src.data_files:
            t = layout.read_parquet(path)
            idx = t["index"].to_numpy()
            t = t.filter(pa.array(mask[idx]))
            tables.append(t.select(tables[0].column_names) if tables else t)
        data = pa.concat_tables(tables).sort_by("index")
        n = data.num_rows
        data = set_columns(data, {
            "episode_index": pa.array(remap[data["episode_index"].to_numpy()]),
            "index": pa.array(np.arange(n, dtype=np.int64)),
            "task_index": pa.array(task_map[data["task_index"].to_numpy()]),
        })
        data_chunk, data_file = write_data_files(tmp, data, lengths, info, (0, 0))
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        cols = {
            "episode_index": pa.array(np.arange(len(keep), dtype=np.int64)),
            "data/chunk_index": pa.array(data_chunk, pa.int64()),
            "data/file_index": pa.array(data_file, pa.int64()),
            "dataset_from_index": pa.array(starts.astype(np.int64)),
            "dataset_to_index": pa.array((starts + lengths).astype(np.int64)),
        }

        # Video: whole files are linked; mixed files have their kept episodes re-encoded.
        full = src.episode_table
        for cam in cams:
            chunk = full[f"videos/{cam}/chunk_index"].to_numpy()
            file = full[f"videos/{cam}/file_index"].to_numpy()
            key = chunk * 1_000_000 + file
            kept_mask = remap >= 0
            new_chunk = et[f"videos/{cam}/chunk_index"].to_numpy().copy()
            new_file = et[f"videos/{cam}/file_index"].to_numpy().copy()
            new_from = et[f"videos/{cam}/from_timestamp"].to_numpy().copy()
            new_to = et[f"videos/{cam}/to_timestamp"].to_numpy().copy()
            pos = layout.next_file(int(chunk.max()), int(file[chunk == chunk.max()].max()), chunks_size)
            writer = None
            try:
                for k in np.unique(key[kept_mask]):
                    c, f = int(k // 1_000_000), int(k % 1_000_000)
                    rel = layout.video_file(info, cam, c, f)
                    if kept_mask[key == k].all():
                        link_file(src.root / rel, tmp / rel)
                        continue
                    for j, ep in enumerate(keep):
                        if key[ep] != k:
                            continue
                        frames = decode_range(src.root / rel, float(new_from[j]), float(new_to[j]), src.fps)
                        if writer is None:
                            h, w = frames.shape[1:3]
                            writer = VideoWriter(tmp / layout.video_file(info, cam, *pos), src.fps, w, h,
                                                 feats[cam].get("info"))
                        new_from[j], new_to[j] = writer.write(frames)
                        new_chunk[j], new_file[j] = pos
            finally:
                if writer is not None:
                    writer.close()
            cols[f"videos/{cam}/chunk_index"] = pa.array(new_chunk)
            cols[f"videos/{cam}/file_index"] = pa.array(new_file)
            cols[f"videos/{cam}/from_timestamp"] = pa.array(new_from)
            cols[f"videos/{cam}/to_timestamp"] = pa.array(new_to)

        # Numeric stats exact from the kept frames; video stats copied per episode.
        numeric = numeric_features(feats)
        columns = {name: src.column(name)[mask] for name in numeric
                   if name not in ("episode_index", "index", "task_index")}
        columns["episode_index"] = remap[frame_ep[mask]]
        columns["index"] = np.arange(n, dtype=np.int64)
        columns["task_index"] = task_map[src.column("task_index")[mask]]
        all_stats = write_episode_meta_and_stats(tmp, info, set_columns(et, cols), columns, lengths, tasks)
        write_sidecars(tmp, sidecars)
        finish(tmp, info, all_stats, stage, params or {}, [src])
    return Dataset(out)


# ---- 4. new version concatenating datasets ------------------------------------------------------
def concatenate(parts: list[tuple[Dataset, dict[str, np.ndarray]]], out: Path | str, *, stage: str,
                keep: list[str], params: dict | None = None, parents: list[Dataset] | None = None) -> Dataset:
    """One dataset holding every episode of each part, in order, with the non-video features in
    ``keep`` (every part must have them, or give them as an extra column) and the video features
    of the first part.

    Each part may add per-frame columns (its global frame order). Video files are hard-linked
    under new file numbers; data parquet and episode metadata are rewritten with offset indices,
    tasks are merged, numeric stats are recomputed exactly, and the episodes sidecars are
    concatenated (other sidecars come from the first part).
    """
    out = check_target(Path(out))
    first = parts[0][0]
    info = json.loads(json.dumps(first.info))
    cams = layout.video_keys(info)
    for ds, extra in parts:
        if ds.fps != first.fps:
            raise BadInput(f"{ds.root}: fps {ds.fps} differs from {first.root} ({first.fps})")
        for cam in cams:
            a, b = first.features[cam], ds.features.get(cam)
            if b is None or a["shape"] != b["shape"] or (a.get("info") or {}).get("video.codec") != (
                    b.get("info") or {}).get("video.codec"):
                raise BadInput(f"{ds.root}: camera {cam!r} missing or unlike {first.root}'s (shape, codec)")
        for name in keep:
            if name not in extra and name not in ds.features:
                raise BadInput(f"{ds.root}: missing feature {name!r}")
    feats = {}
    for name in keep:
        given = next((extra[name] for _, extra in parts if name in extra), None)
        feats[name] = first.features.get(name) or feature_for(given)
    for name in RESERVED:
        feats[name] = info["features"][name]
    info["features"] = {**{c: info["features"][c] for c in cams}, **feats}
    tasks: list[str] = []
    for ds, _ in parts:
        tasks += [t for t in ds.tasks if t not in tasks]
    chunks_size = int(info.get("chunks_size") or layout.DEFAULT_CHUNK_SIZE)
    numeric = numeric_features(info["features"])

    with staging(out) as tmp:
        # Sidecars other than episodes, and robot.json, from the first part.
        if (first.root / SIDECAR_DIR).is_dir():
            for path in (first.root / SIDECAR_DIR).iterdir():
                if path.is_file() and path.name not in ("lineage.json", "episodes.parquet"):
                    link_file(path, tmp / SIDECAR_DIR / path.name)
        ep_tables, columns = [], {name: [] for name in numeric}
        side_rows: list[dict] = []
        ep_off = frame_off = 0
        data_pos = (0, 0)
        video_next = {cam: (0, 0) for cam in cams}
        for ds, extra in parts:
            n = ds.num_frames
            tmap = np.array([tasks.index(t) for t in ds.tasks], dtype=np.int64)
            vals = {}
            for name in numeric:
                if name == "episode_index":
                    v = ds.column(name) + ep_off
                elif name == "index":
                    v = np.arange(frame_off, frame_off + n, dtype=np.int64)
                elif name == "task_index":
                    v = tmap[ds.column(name)]
                else:
                    v = extra[name] if name in extra else ds.column(name)
                vals[name] = np.asarray(v)
                columns[name].append(vals[name])
            table = pa.table({name: column_array(vals[name], info["features"][name]) for name in numeric})
            write_episode_row_groups(table, tmp / layout.data_file(info, *data_pos), info["features"])
            et = ds.episode_table
            cols = {
                "episode_index": pa.array(ds.episode_index + ep_off),
                "dataset_from_index": pa.array(ds.from_index + frame_off),
                "dataset_to_index": pa.array(ds.to_index + frame_off),
                "data/chunk_index": pa.array(np.full(ds.num_episodes, data_pos[0], np.int64)),
                "data/file_index": pa.array(np.full(ds.num_episodes, data_pos[1], np.int64)),
            }
            data_pos = layout.next_file(*data_pos, chunks_size)
            for cam in cams:
                old = list(zip(et[f"videos/{cam}/chunk_index"].to_pylist(), et[f"videos/{cam}/file_index"].to_pylist(),
                               strict=True))
                mapping = {}
                for key in sorted(set(old)):
                    mapping[key] = video_next[cam]
                    link_file(ds.root / layout.video_file(ds.info, cam, *key),
                              tmp / layout.video_file(info, cam, *video_next[cam]))
                    video_next[cam] = layout.next_file(*video_next[cam], chunks_size)
                cols[f"videos/{cam}/chunk_index"] = pa.array([mapping[k][0] for k in old], pa.int64())
                cols[f"videos/{cam}/file_index"] = pa.array([mapping[k][1] for k in old], pa.int64())
            keep_cols = [c for c in et.column_names if not c.startswith("stats/")
                         or any(c.startswith(f"stats/{cam}/") for cam in cams)]
            ep_tables.append(set_columns(et.select(keep_cols), cols))
            for row in ds.episodes_sidecar.to_pylist():
                side_rows.append({**row, "episode_index": row["episode_index"] + ep_off})
            ep_off += ds.num_episodes
            frame_off += n

        lengths = np.concatenate([ds.lengths for ds, _ in parts])
        full = {name: np.concatenate(v) for name, v in columns.items()}
        et = pa.concat_tables(ep_tables, promote_options="permissive")
        all_stats = write_episode_meta_and_stats(tmp, info, et, full, lengths, tasks)
        write_sidecars(tmp, {"episodes": validate_episodes(rows_to_table(side_rows), ep_off, "episodes sidecar")})
        finish(tmp, info, all_stats, stage, params or {}, parents or [ds for ds, _ in parts])
    return Dataset(out)


# ---- 5. new version with extra files (trainer sidecars in other tools' conventions) -----------------
def with_files(src: Dataset, files: dict[str, pa.Table], out: Path | str, *, stage: str,
               params: dict | None = None) -> Dataset:
    """A new version of ``src`` (every file hard-linked) plus parquet ``files`` at relative paths
    inside the dataset, e.g. ``meta/advantages_tacodata.parquet``."""
    out = check_target(Path(out))
    for rel in files:
        p = Path(rel)
        if p.is_absolute() or ".." in p.parts or rel in (layout.INFO, layout.STATS, LINEAGE):
            raise BadInput(f"{rel}: not a path a sidecar may take inside a dataset")
    with staging(out) as tmp:
        link_tree(src.root, tmp, skip=[LINEAGE, *files])
        for rel, table in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, tmp / rel)
        finish_lineage(tmp, stage, params or {}, [src])
    return Dataset(out)

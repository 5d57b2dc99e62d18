"""Writing new dataset versions (CONTRACT §3): columns added or replaced, subsets of episodes,
concatenations, extra files; episodes appended from arrays are in ``append``.

Each operation is a short composition of the per-file-kind parts: ``staging`` (build beside the
target, rename when complete, hard-link what does not change), ``data_files``, ``episode_meta``
(episode rows, stats, tasks, info totals, lineage), ``video_files`` and ``sidecar``. The input is
only read.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa

from tacodata.dataset import layout
from tacodata.dataset.append import Episode, append_episodes, new_info
from tacodata.dataset.core import Dataset
from tacodata.dataset.data_files import (
    column_array,
    feature_for,
    kept_rows,
    location_columns,
    numeric_features,
    rewrite_with_columns,
    set_columns,
    write_data_files,
    write_episode_row_groups,
)
from tacodata.dataset.episode_meta import (
    exact_stats,
    finish,
    finish_lineage,
    frame_ranges,
    rewrite_episodes_meta,
    with_stats,
    write_rewritten_episodes,
)
from tacodata.dataset.layout import RESERVED, sidecar_rel
from tacodata.dataset.sidecar import renumber, rows_to_table, validate_episodes, write_sidecars
from tacodata.dataset.staging import check_target, link_file, link_tree, staged_dir
from tacodata.dataset.video_files import relink_videos, select_videos
from tacodata.errors import BadInput, NothingKept
from tacodata.stats import StageStats

__all__ = ["Episode", "append_episodes", "check_target", "concatenate", "new_info", "select_episodes",
           "with_columns", "with_files"]


# ---- new version with added or replaced columns ---------------------------------------------------
def _column_features(src: Dataset, columns: dict[str, np.ndarray], frames: int,
                     names: dict[str, list[str]] | None) -> dict[str, dict]:
    """info.json features of per-frame ``columns`` added to (or replacing some of) ``src``'s,
    after checking that they may be written and have ``frames`` values each."""
    feats = {}
    for name, values in columns.items():
        if name in RESERVED or src.features.get(name, {}).get("dtype") in ("video", "image"):
            raise BadInput(f"column {name!r} cannot be replaced")
        if "/" in name:
            raise BadInput(f"column name {name!r} must not contain '/'")
        if len(values) != frames:
            raise BadInput(f"column {name!r} has {len(values)} values; {src.root} has {frames} frames"
                           + (" in the kept episodes" if frames != src.num_frames else ""))
        feats[name] = feature_for(values, (names or {}).get(name))
    return feats


def with_columns(src: Dataset, columns: dict[str, np.ndarray], out: Path | str, *, stage: str,
                 params: dict | None = None, names: dict[str, list[str]] | None = None,
                 sidecars: dict[str, pa.Table | dict] | None = None, stage_stats: StageStats | None = None) -> Dataset:
    """A new version of ``src`` with per-frame ``columns`` (global index order) added or replaced.

    Rewrites only data/ parquet, info.json, stats.json and the meta/episodes stats of those
    columns; everything else (videos included) is hard-linked.
    """
    out = check_target(out, [src])
    feats = _column_features(src, columns, src.num_frames, names)
    replaced = list(map(sidecar_rel, sidecars or {}))
    if not columns:  # only sidecars change: every other file is linked
        with staged_dir(out) as tmp:
            link_tree(src.root, tmp, skip=replaced)
            write_sidecars(tmp, sidecars)
            finish_lineage(tmp, stage, params or {}, [src], stage_stats)
        return Dataset(out)

    info = layout.copy_info(src.info)
    info["features"].update(feats)
    glob, per = exact_stats(columns, src.lengths)
    with staged_dir(out) as tmp:
        link_tree(src.root, tmp, skip=["data", layout.INFO, layout.STATS, layout.EPISODES_DIR, *replaced])
        rewrite_with_columns(src, tmp, info, {n: column_array(v, feats[n]) for n, v in columns.items()})
        rewrite_episodes_meta(tmp, with_stats(src.episode_table, per))
        all_stats = layout.read_json(src.root / layout.STATS) if (src.root / layout.STATS).is_file() else {}
        write_sidecars(tmp, sidecars)
        finish(tmp, info, {**all_stats, **glob}, stage, params or {}, [src], stage_stats)
    return Dataset(out)


# ---- new version holding a subset of episodes ---------------------------------------------------
def select_episodes(src: Dataset, keep: Iterable[int], out: Path | str, *, stage: str,
                    params: dict | None = None, sidecars: dict[str, pa.Table | dict] | None = None,
                    columns: dict[str, np.ndarray] | None = None,
                    names: dict[str, list[str]] | None = None, stage_stats: StageStats | None = None) -> Dataset:
    """A new version with only the episodes in ``keep`` (renumbered 0..K-1 in their order).

    ``columns`` adds or replaces per-frame features of the kept frames (in the new order, as
    :func:`with_columns` does), so a selection with derived values is one version.

    Video files whose episodes are all kept are hard-linked; a file that also holds dropped
    episodes has its kept episodes re-encoded (with the dataset's codec settings and file size)
    into new files. Sidecar tables with an ``episode_index`` column are filtered and renumbered
    the same way.
    """
    out = check_target(out, [src])
    keep = sorted(set(int(k) for k in keep))
    if not keep:
        raise NothingKept("no episodes selected")
    bad = [k for k in keep if not 0 <= k < src.num_episodes]
    if bad:
        raise BadInput(f"{src.root}: no episode {bad[0]} (dataset has {src.num_episodes})")
    info = layout.copy_info(src.info)
    remap = np.full(src.num_episodes, -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    lengths = src.lengths[keep]
    frame_ep = src.frame_episode()
    mask = remap[frame_ep] >= 0
    n = int(mask.sum())
    # Tasks: only those still used, in their old order.
    used = np.unique(src.column("task_index")[mask]).tolist()
    task_map = np.full(len(src.tasks), -1, dtype=np.int64)
    task_map[used] = np.arange(len(used))
    tasks = [src.tasks[i] for i in used]
    renumbered = {"episode_index": remap[frame_ep[mask]], "index": np.arange(n, dtype=np.int64),
                  "task_index": task_map[src.column("task_index")[mask]]}
    extra = dict(columns or {})
    info["features"].update(_column_features(src, extra, n, names))

    with staged_dir(out) as tmp:
        link_tree(src.root, tmp, skip=["data", "videos", layout.INFO, layout.STATS, layout.TASKS,
                                       layout.EPISODES_DIR, layout.SIDECAR_DIR])
        for path in layout.sidecar_files(src.root):
            table = layout.read_parquet(path) if path.suffix == ".parquet" else None
            if table is not None and "episode_index" in table.column_names:
                write_sidecars(tmp, {path.name: renumber(table, remap)})
            else:
                link_file(path, tmp / layout.sidecar_rel(path.name))

        data = kept_rows(src, mask)
        data = set_columns(data, {k: pa.array(v) for k, v in renumbered.items()})
        data = set_columns(data, {k: column_array(v, info["features"][k]) for k, v in extra.items()})
        cols = {"episode_index": pa.array(np.arange(len(keep), dtype=np.int64)),
                **location_columns(*write_data_files(tmp, data, lengths, info, (0, 0))), **frame_ranges(lengths)}
        for cam in layout.video_keys(info):
            cols.update(select_videos(src, tmp, info, cam, keep))
        # Numeric stats exact from the kept frames; video stats copied per episode.
        stat_cols = {name: extra[name] if name in extra else src.column(name)[mask]
                     for name in numeric_features(info["features"]) if name not in renumbered}
        stat_cols.update(renumbered)
        et = set_columns(src.episode_table.take(pa.array(keep)), cols)
        all_stats = write_rewritten_episodes(tmp, info, et, stat_cols, lengths, tasks)
        write_sidecars(tmp, sidecars)
        finish(tmp, info, all_stats, stage, params or {}, [src], stage_stats)
    return Dataset(out)


# ---- new version concatenating datasets ------------------------------------------------------------
def _concat_info(parts: list[tuple[Dataset, dict[str, np.ndarray]]], keep: list[str]) -> dict:
    """info.json of the concatenation, after checking that the parts agree."""
    first = parts[0][0]
    info = layout.copy_info(first.info)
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
    return info


def concatenate(parts: list[tuple[Dataset, dict[str, np.ndarray]]], out: Path | str, *, stage: str,
                keep: list[str], params: dict | None = None, parents: list[Dataset] | None = None,
                stage_stats: StageStats | None = None) -> Dataset:
    """One dataset holding every episode of each part, in order, with the non-video features in
    ``keep`` (every part must have them, or give them as an extra column) and the video features
    of the first part.

    Each part may add per-frame columns (its global frame order). Video files are hard-linked
    under new file numbers; data parquet and episode metadata are rewritten with offset indices,
    tasks are merged, numeric stats are recomputed exactly, and the episodes sidecars are
    concatenated (other sidecars come from the first part).
    """
    out = check_target(out, [ds for ds, _ in parts])
    info = _concat_info(parts, keep)
    cams = layout.video_keys(info)
    tasks: list[str] = []
    for ds, _ in parts:
        tasks += [t for t in ds.tasks if t not in tasks]
    numeric = numeric_features(info["features"])

    with staged_dir(out) as tmp:
        for path in layout.sidecar_files(parts[0][0].root):  # other sidecars, robot.json, from the first part
            if path.name != "episodes.parquet":
                link_file(path, tmp / layout.sidecar_rel(path.name))
        ep_tables, columns, side_rows = [], {name: [] for name in numeric}, []
        ep_off = frame_off = 0
        data_pos, video_pos = (0, 0), {cam: (0, 0) for cam in cams}
        for ds, extra in parts:
            tmap = np.array([tasks.index(t) for t in ds.tasks], dtype=np.int64)
            derived = {"episode_index": ds.column("episode_index") + ep_off,
                       "index": np.arange(frame_off, frame_off + ds.num_frames, dtype=np.int64),
                       "task_index": tmap[ds.column("task_index")]}
            vals = {name: np.asarray(derived[name] if name in derived else
                                     extra[name] if name in extra else ds.column(name)) for name in numeric}
            for name in numeric:
                columns[name].append(vals[name])
            table = pa.table({name: column_array(vals[name], info["features"][name]) for name in numeric})
            write_episode_row_groups(table, tmp / layout.data_file(info, *data_pos), info["features"])
            cols = {"episode_index": pa.array(ds.episode_index + ep_off), **frame_ranges(ds.lengths, frame_off),
                    **location_columns([data_pos[0]] * ds.num_episodes, [data_pos[1]] * ds.num_episodes)}
            data_pos = layout.next_file(*data_pos, layout.chunks_size(info))
            for cam in cams:
                relinked, video_pos[cam] = relink_videos(ds, tmp, info, cam, video_pos[cam])
                cols.update(relinked)
            et = ds.episode_table
            keep_cols = [c for c in et.column_names if not c.startswith("stats/")
                         or any(c.startswith(f"stats/{cam}/") for cam in cams)]
            ep_tables.append(set_columns(et.select(keep_cols), cols))
            side_rows += [{**row, "episode_index": row["episode_index"] + ep_off}
                          for row in ds.episodes_sidecar.to_pylist()]
            ep_off += ds.num_episodes
            frame_off += ds.num_frames

        lengths = np.concatenate([ds.lengths for ds, _ in parts])
        full = {name: np.concatenate(v) for name, v in columns.items()}
        et = pa.concat_tables(ep_tables, promote_options="permissive")
        all_stats = write_rewritten_episodes(tmp, info, et, full, lengths, tasks)
        write_sidecars(tmp, {"episodes": validate_episodes(rows_to_table(side_rows), ep_off, "episodes sidecar")})
        finish(tmp, info, all_stats, stage, params or {}, parents or [ds for ds, _ in parts], stage_stats)
    return Dataset(out)


# ---- new version with extra files (trainer sidecars in other tools' conventions) ----------------------
def with_files(src: Dataset, files: dict[str, pa.Table], out: Path | str, *, stage: str,
               params: dict | None = None, stage_stats: StageStats | None = None) -> Dataset:
    """A new version of ``src`` (every file hard-linked) plus parquet ``files`` at relative paths
    inside the dataset, e.g. ``meta/advantages_tacodata.parquet``."""
    import pyarrow.parquet as pq

    out = check_target(out, [src])
    for rel in files:
        p = Path(rel)
        if p.is_absolute() or ".." in p.parts or rel in (layout.INFO, layout.STATS, *layout.VERSION_OWN):
            raise BadInput(f"{rel}: not a path a sidecar may take inside a dataset")
    with staged_dir(out) as tmp:
        link_tree(src.root, tmp, skip=list(files))
        for rel, table in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, tmp / rel)
        finish_lineage(tmp, stage, params or {}, [src], stage_stats)
    return Dataset(out)

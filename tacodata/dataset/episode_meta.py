"""Episode metadata and statistics of a version: meta/episodes rows with their ``stats/*``
columns, meta/stats.json, meta/tasks.parquet, the totals in info.json, and lineage.

Numeric stats are always exact (recomputed from whole columns); video stats, which would need
decoding, are carried per episode and aggregated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tacodata.dataset import layout, stats
from tacodata.dataset.core import Dataset
from tacodata.dataset.data_files import set_columns
from tacodata.dataset.layout import STAT_NAMES
from tacodata.dataset.lineage import content_id, write_lineage
from tacodata.stats import StageStats


# ---- stats columns ---------------------------------------------------------------------------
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


def episode_stats_from_table(table: pa.Table, name: str) -> list[dict[str, np.ndarray]]:
    """Per-episode stats of one feature read back from meta/episodes columns."""
    cols = {s: table[f"stats/{name}/{s}"].to_pylist() for s in STAT_NAMES}
    return [{s: np.asarray(cols[s][i]) for s in STAT_NAMES} for i in range(table.num_rows)]


def exact_stats(columns: dict[str, np.ndarray], lengths: np.ndarray) -> tuple[dict, dict]:
    """(stats.json entries, per-episode stats) computed from whole columns."""
    glob, per = {}, {}
    for name, values in columns.items():
        glob[name] = stats.to_json(stats.global_stats(values))
        per[name] = stats.segment_stats(values, lengths)
    return glob, per


def with_stats(episodes: pa.Table, per: dict[str, dict[str, np.ndarray]]) -> pa.Table:
    """Episode rows with the per-episode stats of each feature in ``per`` set, in lerobot's order."""
    cols: dict[str, pa.Array] = {}
    for name, values in per.items():
        cols.update(stats_columns(name, values))
    return order_episode_columns(set_columns(episodes, cols))


def video_stats_json(info: dict, episodes: pa.Table, extra: dict[str, list] | None = None) -> dict:
    """stats.json entries of the cameras, aggregated from the rows' per-episode stats (plus
    ``extra`` per-episode stats of new episodes)."""
    return {cam: stats.to_json(stats.aggregate(episode_stats_from_table(episodes, cam) + (extra or {}).get(cam, [])))
            for cam in layout.video_keys(info)}


# ---- meta/episodes files ---------------------------------------------------------------------------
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


def write_episodes_meta(root: Path, table: pa.Table, start: tuple[int, int] = (0, 0)) -> None:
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


def rewrite_episodes_meta(root: Path, table: pa.Table) -> None:
    """meta/episodes rows back into the files their ``meta/episodes/*`` columns name."""
    chunk_col = table["meta/episodes/chunk_index"].to_numpy()
    file_col = table["meta/episodes/file_index"].to_numpy()
    for chunk, file in sorted(set(zip(chunk_col.tolist(), file_col.tolist(), strict=True))):
        path = root / layout.episodes_file(chunk, file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table.filter(pa.array((chunk_col == chunk) & (file_col == file))), path)


def frame_ranges(lengths: np.ndarray, base: int = 0) -> dict[str, pa.Array]:
    """``dataset_from_index``/``dataset_to_index`` of consecutive episodes of ``lengths``."""
    starts = base + np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return {"dataset_from_index": pa.array(starts),
            "dataset_to_index": pa.array(starts + np.asarray(lengths, np.int64))}


def after_last(episodes: pa.Table, prefix: str, info: dict) -> tuple[int, int]:
    """The first free (chunk, file) after those the rows name under ``prefix`` (e.g. ``data``)."""
    pairs = zip(episodes[f"{prefix}/chunk_index"].to_pylist(), episodes[f"{prefix}/file_index"].to_pylist(),
                strict=True)
    return layout.next_file(*max(pairs), layout.chunks_size(info))


def write_rewritten_episodes(tmp: Path, info: dict, episodes: pa.Table, columns: dict[str, np.ndarray],
                             lengths: np.ndarray, tasks: list[str]) -> dict:
    """For a version whose episodes are all rewritten: exact stats of the numeric ``columns``
    (per episode into the episode rows, globally returned for stats.json), video stats
    aggregated from the rows' per-episode ones, one meta/episodes file, tasks.parquet, and the
    totals in ``info``. Returns the stats.json document."""
    glob, per = exact_stats(columns, lengths)
    et = with_stats(episodes, per)
    write_episodes_meta(tmp, et, (0, 0))
    layout.write_tasks(tmp, tasks)
    set_totals(info, et.num_rows, int(np.sum(lengths)), len(tasks))
    return {**glob, **video_stats_json(info, et)}


def set_totals(info: dict, episodes: int, frames: int, tasks: int) -> None:
    info.update(total_episodes=episodes, total_frames=frames, total_tasks=tasks)


# ---- info.json, stats.json and lineage: a version's last files -----------------------------------------
def finish(tmp: Path, info: dict, all_stats: dict, stage: str, params: dict, parents: list[Dataset],
           stage_stats: StageStats | None = None) -> None:
    info = dict(info)
    info["splits"] = {"train": f"0:{info['total_episodes']}"}
    layout.write_json(tmp / layout.INFO, info)
    layout.write_json(tmp / layout.STATS, all_stats)
    finish_lineage(tmp, stage, params, parents, stage_stats)


def finish_lineage(tmp: Path, stage: str, params: dict, parents: list[Dataset],
                   stage_stats: StageStats | None = None) -> None:
    # A parent without lineage (e.g. recorded by lerobot) is identified by its content hash.
    lineage_parents = [((p.lineage or {}).get("id") or content_id(p.root), p.root.resolve()) for p in parents]
    write_lineage(tmp, stage, params, lineage_parents, stage_stats)

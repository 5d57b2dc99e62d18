"""Data files of a version: the per-frame parquet (one row group per episode, as lerobot writes).

Numeric and string features live here; video features are mp4 files (see ``video_files``).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tacodata.dataset import layout
from tacodata.dataset.core import Dataset
from tacodata.errors import BadInput


def numeric_features(features: dict) -> list[str]:
    return [k for k, f in features.items() if f["dtype"] not in ("video", "image", "string")]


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


def set_columns(table: pa.Table, columns: dict[str, pa.Array]) -> pa.Table:
    """``table`` with ``columns`` replaced in place or appended."""
    for name, arr in columns.items():
        if name in table.column_names:
            table = table.set_column(table.column_names.index(name), name, arr)
        else:
            table = table.append_column(name, arr)
    return table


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
    limit = layout.file_limit_bytes(info, "data")
    per_chunk = layout.chunks_size(info)
    per_row = max(1.0, table.nbytes / max(1, table.num_rows))
    chunks, files, pos, start_row, acc = [], [], start, 0, 0
    for n in lengths:
        if acc and (acc + n) * per_row > limit:
            write_episode_row_groups(table.slice(start_row, acc), tmp / layout.data_file(info, *pos), info["features"])
            pos, start_row, acc = layout.next_file(*pos, per_chunk), start_row + acc, 0
        chunks.append(pos[0])
        files.append(pos[1])
        acc += int(n)
    write_episode_row_groups(table.slice(start_row, acc), tmp / layout.data_file(info, *pos), info["features"])
    return chunks, files


def rewrite_with_columns(src: Dataset, tmp: Path, info: dict, columns: dict[str, pa.Array]) -> None:
    """Every data file of ``src`` again under its own name, with ``columns`` (global frame order)
    set in it; row groups stay one per episode."""
    for path in src.data_files:
        table = layout.read_parquet(path)
        rows = pa.array(table["index"].to_numpy())
        table = set_columns(table, {name: arr.take(rows) for name, arr in columns.items()})
        write_episode_row_groups(table, tmp / path.relative_to(src.root), info["features"])


def kept_rows(src: Dataset, mask: np.ndarray) -> pa.Table:
    """The rows of ``src`` whose frame ``mask`` (global index order) is set, in index order."""
    tables = []
    for path in src.data_files:
        t = layout.read_parquet(path)
        t = t.filter(pa.array(mask[t["index"].to_numpy()]))
        tables.append(t.select(tables[0].column_names) if tables else t)
    return pa.concat_tables(tables).sort_by("index")


def location_columns(chunks: list[int], files: list[int]) -> dict[str, pa.Array]:
    """The ``data/chunk_index`` and ``data/file_index`` episode columns."""
    return {"data/chunk_index": pa.array(chunks, pa.int64()), "data/file_index": pa.array(files, pa.int64())}

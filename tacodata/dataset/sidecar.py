"""The episodes sidecar ``meta/tacodata/episodes.parquet`` (CONTRACT §2): schema and checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from tacodata.errors import BadInput, MissingColumn

SOURCES = ("demo", "rollout", "imagined")
OUTCOMES = ("success", "failure", "unknown")

BASE_SCHEMA = pa.schema([
    ("episode_index", pa.int64()),
    ("source", pa.string()),
    ("outcome", pa.string()),
    ("failure_onset", pa.int64()),
    ("keyframes", pa.list_(pa.int64())),
])
# Columns imagined candidates carry (and filter adds).
OPTIONAL_TYPES = {
    "parent_episode": pa.int64(),
    "anchor_frame": pa.int64(),
    "seed": pa.int64(),
    "gain": pa.float64(),
    "valid": pa.bool_(),
    "reason": pa.string(),
    "anchor_progress": pa.float64(),  # imagine: p̂[t] of the real anchor
    "anchor_state": pa.list_(pa.float64()),  # imagine: observation.state at the anchor
    "keyframe_values": pa.list_(pa.float64()),  # annotate: the value reached at each keyframe
    "estimated_onset": pa.int64(),  # anchor: t* (−1 when the candidate set is empty or not a failed rollout)
    # the simulator's ground truth of outcome-only rollouts: evaluation only, no stage reads it
    "eval_keyframes": pa.list_(pa.int64()),
    "eval_keyframe_values": pa.list_(pa.float64()),
    "eval_failure_onset": pa.int64(),
    "eval_task_score": pa.float64(),
}


def default_row(episode_index: int) -> dict:
    return {"episode_index": episode_index, "source": "rollout", "outcome": "unknown",
            "failure_onset": -1, "keyframes": []}


def default_episodes(n: int) -> pa.Table:
    return rows_to_table([default_row(i) for i in range(n)])


def rows_to_table(rows: list[dict]) -> pa.Table:
    """Sidecar rows (dicts) → table with the contract's types; missing base fields defaulted."""
    full = [{**default_row(int(r.get("episode_index", i))), **r} for i, r in enumerate(rows)]
    extra = sorted({k for r in full for k in r} - set(BASE_SCHEMA.names))
    fields = list(BASE_SCHEMA) + [pa.field(k, OPTIONAL_TYPES.get(k, _infer(full, k))) for k in extra]
    schema = pa.schema(fields)
    cols = {f.name: pa.array([r.get(f.name) for r in full], f.type) for f in schema}
    return pa.table(cols, schema=schema)


def _infer(rows: list[dict], key: str) -> pa.DataType:
    return pa.array([r.get(key) for r in rows]).type


def validate_episodes(table: pa.Table, num_episodes: int, where: Path | str) -> pa.Table:
    """Check a sidecar against the contract; returns it sorted by episode_index."""
    missing = [n for n in BASE_SCHEMA.names if n not in table.column_names]
    if missing:
        raise MissingColumn(f"{where}: missing column(s) {', '.join(missing)}")
    table = table.sort_by("episode_index")
    idx = table["episode_index"].to_numpy()
    if not np.array_equal(idx, np.arange(num_episodes)):
        raise BadInput(f"{where}: needs one row per episode 0..{num_episodes - 1}, "
                        f"has {table.num_rows} rows")
    for col, allowed in (("source", SOURCES), ("outcome", OUTCOMES)):
        values = table[col].to_pylist()
        bad = [(i, v) for i, v in enumerate(values) if v not in allowed]
        if bad:
            i, v = bad[0]
            raise BadInput(f"{where}: episode {i}: {col} {v!r} is not one of {', '.join(allowed)}")
    return table


# ---- writing sidecars into a staged version ---------------------------------------------------------
def write_sidecars(tmp: Path, sidecars: dict[str, pa.Table | dict] | None) -> None:
    """Parquet tables and JSON documents under ``meta/tacodata`` of the staged version ``tmp``."""
    import pyarrow.parquet as pq

    from tacodata.dataset.layout import sidecar_path, write_json

    for name, value in (sidecars or {}).items():
        path = sidecar_path(tmp, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            path.unlink()  # a hard link to the parent's file: replace, never write through
        if isinstance(value, pa.Table):
            pq.write_table(value, path)
        else:
            write_json(path, value)


def renumber(table: pa.Table, remap: np.ndarray) -> pa.Table:
    """Rows of a sidecar table whose ``episode_index`` ``remap`` keeps (>= 0), renumbered by it."""
    idx = table["episode_index"].to_numpy()
    ok = (idx >= 0) & (idx < len(remap))
    ok[ok] &= remap[idx[ok]] >= 0
    table = table.filter(pa.array(ok))
    col = table.column_names.index("episode_index")
    return table.set_column(col, "episode_index", pa.array(remap[idx[ok]]))

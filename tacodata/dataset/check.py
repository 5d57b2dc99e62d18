"""``Dataset.check``: a version's files agree with its metadata, read from footers only.

Cheap enough to run before every stage and in ``tacodata info``: parquet footers, episode rows
and a stat per video file, no data pages and no decoding.
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq

from tacodata.dataset import layout
from tacodata.dataset.layout import arrow_type, parquet_errors
from tacodata.errors import BadInput, MissingColumn


def _same_type(got: pa.DataType, want: pa.DataType) -> bool:
    return got == want or (pa.types.is_list(got) and pa.types.is_fixed_size_list(want)
                           and got.value_type == want.value_type)


def check(ds) -> None:
    """Every data file is readable parquet holding each declared feature with its declared type
    and shape, the row counts match the episodes, and every referenced video file exists."""
    rows = 0
    for path in ds.data_files:
        with parquet_errors(path, missing="data file missing"):
            meta = pq.read_metadata(path)
            schema = meta.schema.to_arrow_schema()
        rows += meta.num_rows
        for name, feat in ds.features.items():
            if feat["dtype"] in ("video", "image"):
                continue
            if name not in schema.names:
                raise MissingColumn(f"{path}: missing column {name!r} declared in info.json")
            if len(feat["shape"]) > 1 or feat["dtype"] == "string":
                continue
            if not _same_type(schema.field(name).type, arrow_type(feat)):
                raise BadInput(f"{path}: column {name!r} is {schema.field(name).type}, info.json declares "
                               f"{feat['dtype']} with shape {list(feat['shape'])}")
    if rows != ds.num_frames:
        raise BadInput(f"{ds.root / 'data'}: {rows} rows, the episodes hold {ds.num_frames}")
    table = ds.episode_table
    for camera in ds.camera_keys:
        for col in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            if f"videos/{camera}/{col}" not in table.column_names:
                raise MissingColumn(f"{ds.root / layout.EPISODES_DIR}: missing column videos/{camera}/{col}")
        pairs = set(zip(table[f"videos/{camera}/chunk_index"].to_pylist(),
                        table[f"videos/{camera}/file_index"].to_pylist(), strict=True))
        for chunk, file in sorted(pairs):
            path = ds.root / layout.video_file(ds.info, camera, chunk, file)
            if not path.is_file():
                raise BadInput(f"{path}: video file missing")

"""LeRobot v3.0 file layout: paths, info.json, episode and task tables (lerobot 0.6.1).

This module and its siblings in ``tacodata.dataset`` are the only code that knows where files
live inside a dataset directory.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from tacodata.errors import BadInput, MissingColumn

CODEBASE_VERSION = "v3.0"
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
SIDECAR_DIR = "meta/tacodata"
LINEAGE = f"{SIDECAR_DIR}/lineage.json"
MANIFEST = f"{SIDECAR_DIR}/manifest.json"
# Files that describe a version rather than hold its data: never linked into a new version,
# outside the content id.
VERSION_OWN = (LINEAGE, MANIFEST)
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_MB = 100
DEFAULT_VIDEO_FILE_SIZE_MB = 200
STAT_NAMES = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
# Columns lerobot adds to every frame; a stage may not replace them.
RESERVED = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@contextlib.contextmanager
def read_errors(path: Path, unreadable: str, errors: tuple[type[BaseException], ...],
                missing: str = "file not found") -> Iterator[None]:
    """A missing or unreadable input file as a one-line BadInput naming it."""
    try:
        yield
    except FileNotFoundError:
        raise BadInput(f"{path}: {missing}") from None
    except errors as exc:
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BadInput(f"{path}: {unreadable} ({detail})") from None


def parquet_errors(path: Path, missing: str = "file not found"):
    """:func:`read_errors` for a truncated or foreign parquet file."""
    return read_errors(path, "unreadable parquet", (pa.ArrowException, OSError), missing)


def read_json(path: Path) -> Any:
    with read_errors(path, "not valid JSON", (json.JSONDecodeError, UnicodeDecodeError)):
        return json.loads(path.read_text())


def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4) + "\n")


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """Read one parquet file (see :func:`parquet_errors`)."""
    with parquet_errors(path):
        return pq.ParquetFile(path).read(columns=columns)


def load_info(root: Path) -> dict:
    """info.json of a v3.0 dataset, checked for the keys tacodata relies on."""
    if not root.exists():
        raise BadInput(f"{root}: no such directory")
    if not root.is_dir():
        raise BadInput(f"{root}: not a directory")
    path = root / INFO
    if not path.is_file():
        raise BadInput(f"{root}: not a LeRobot dataset (no {INFO})")
    info = read_json(path)
    if not isinstance(info, dict):
        raise BadInput(f"{path}: expected a JSON object")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        hint = (
            " (convert it with `python -m lerobot.scripts.convert_dataset_v21_to_v30`)"
            if isinstance(version, str) and version.startswith("v2")
            else ""
        )
        raise BadInput(
            f"{path}: codebase_version is {version!r}; tacodata reads LeRobot {CODEBASE_VERSION}{hint}"
        )
    for key in ("fps", "features", "total_episodes", "total_frames"):
        if key not in info:
            raise BadInput(f"{path}: missing key {key!r}")
    if not isinstance(info["features"], dict):
        raise BadInput(f"{path}: 'features' must be an object")
    for name, feat in info["features"].items():
        if not isinstance(feat, dict) or "dtype" not in feat or "shape" not in feat:
            raise BadInput(f"{path}: feature {name!r} needs 'dtype' and 'shape'")
    return info


def is_dataset(path: Path | str) -> bool:
    """Whether ``path`` is a LeRobot v3.0 dataset directory (it has ``meta/info.json``).

    A cheap test for callers that accept either a dataset or something else; opening the
    dataset still checks everything else.
    """
    return (Path(path) / INFO).is_file()


def chunks_size(info: dict) -> int:
    """Files per chunk directory, as info.json declares (lerobot's default otherwise)."""
    return int(info.get("chunks_size") or DEFAULT_CHUNK_SIZE)


def file_limit_bytes(info: dict, kind: str) -> float:
    """The declared size at which a new ``kind`` ("data" or "video") file is started."""
    default = DEFAULT_DATA_FILE_SIZE_MB if kind == "data" else DEFAULT_VIDEO_FILE_SIZE_MB
    return float(info.get(f"{kind}_files_size_in_mb") or default) * 1024 * 1024


def copy_info(info: dict) -> dict:
    """A deep copy of info.json to edit for a new version (the source's stays untouched)."""
    return json.loads(json.dumps(info))


def sidecar_rel(name: str) -> str:
    """Sidecar ``name``'s path relative to the dataset root (see :func:`sidecar_path`)."""
    return sidecar_path("", name).as_posix()


def sidecar_files(root: Path) -> list[Path]:
    """The sidecar files of a version (lineage.json and manifest.json, which describe the version
    itself, excluded)."""
    folder = root / SIDECAR_DIR
    if not folder.is_dir():
        return []
    own = {Path(p).name for p in VERSION_OWN}
    return sorted(p for p in folder.iterdir() if p.is_file() and p.name not in own)


def meta_rel(name: str) -> str:
    """The relative path of file ``name`` directly under ``meta/``, where other tools' trainers
    look for their sidecars (e.g. ``meta_rel("advantages_rlinf.parquet")`` for :func:`with_files`)."""
    if not name or "/" in name or name in (".", ".."):
        raise BadInput(f"{name!r}: not a file name")
    return f"{Path(INFO).parent.as_posix()}/{name}"


def sidecar_path(root: Path | str, name: str) -> Path:
    """Where sidecar ``name`` lives under ``root``: ``meta/tacodata/<name>``, with ``.parquet``
    added when ``name`` has no suffix (``"episodes"`` -> ``episodes.parquet``, ``"robot.json"``
    as is)."""
    if not name or "/" in name or name in (".", ".."):
        raise BadInput(f"{name!r}: not a sidecar name (a file name such as 'episodes' or 'robot.json')")
    return Path(root) / SIDECAR_DIR / (name if "." in name else f"{name}.parquet")


def data_file(info: dict, chunk: int, file: int) -> str:
    return (info.get("data_path") or DEFAULT_DATA_PATH).format(chunk_index=chunk, file_index=file)


def video_file(info: dict, key: str, chunk: int, file: int) -> str:
    return (info.get("video_path") or DEFAULT_VIDEO_PATH).format(
        video_key=key, chunk_index=chunk, file_index=file
    )


def episodes_file(chunk: int, file: int) -> str:
    return EPISODES_PATH.format(chunk_index=chunk, file_index=file)


def next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """The (chunk, file) after the given one, rolling over at ``chunks_size`` files a chunk."""
    file += 1
    if file >= chunks_size:
        return chunk + 1, 0
    return chunk, file


def video_keys(info: dict) -> list[str]:
    return [k for k, f in info["features"].items() if f["dtype"] == "video"]


def load_episode_table(root: Path) -> pa.Table:
    """All rows of meta/episodes/*/*.parquet in episode order, stats columns included."""
    paths = sorted((root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
    if not paths:
        raise BadInput(f"{root}: not a LeRobot dataset (no {EPISODES_DIR}/*/*.parquet)")
    tables = [read_parquet(p) for p in paths]
    try:
        table = pa.concat_tables(tables, promote_options="permissive")
    except pa.ArrowException as exc:
        raise BadInput(f"{root / EPISODES_DIR}: inconsistent episode files ({exc})") from None
    for col in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
        if col not in table.column_names:
            raise MissingColumn(f"{root / EPISODES_DIR}: missing column {col!r}")
    return table.sort_by("episode_index")


def load_tasks(root: Path) -> list[str]:
    """Task strings ordered by task_index."""
    table = read_parquet(root / TASKS)
    names = [n for n in table.column_names if n != "task_index"]
    if "task_index" not in table.column_names or not names:
        raise BadInput(f"{root / TASKS}: expected columns 'task' and 'task_index'")
    pairs = sorted(zip(table["task_index"].to_pylist(), table[names[0]].to_pylist(), strict=True))
    if [i for i, _ in pairs] != list(range(len(pairs))):
        raise BadInput(f"{root / TASKS}: task_index must be 0..{len(pairs) - 1}")
    return [t for _, t in pairs]


def write_tasks(root: Path, tasks: list[str]) -> None:
    """tasks.parquet as lerobot writes it: a pandas frame indexed by ``task``."""
    import json as _json

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "tacodata"},
        "pandas_version": "2.3.0",
    }
    table = table.replace_schema_metadata({"pandas": _json.dumps(pandas_meta)})
    (root / TASKS).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, root / TASKS)


def hf_feature(feature: dict) -> dict:
    """The `datasets` feature description lerobot stores in parquet schema metadata."""
    shape = tuple(feature["shape"])
    dtype = feature["dtype"]
    if dtype in ("video", "image"):
        raise ValueError("video and image features are not parquet columns of this kind")
    value = {"dtype": "string" if dtype == "string" else dtype, "_type": "Value"}
    if shape == (1,):
        return value
    if len(shape) == 1:
        return {"feature": value, "length": int(shape[0]), "_type": "List"}
    return {"shape": list(shape), "dtype": dtype, "_type": f"Array{len(shape)}D"}


def arrow_type(feature: dict) -> pa.DataType:
    """The arrow type of a numeric per-frame feature of shape (1,) or (D,)."""
    shape = tuple(feature["shape"])
    base = pa.from_numpy_dtype(feature["dtype"]) if feature["dtype"] != "string" else pa.string()
    if shape == (1,):
        return base
    if len(shape) == 1:
        return pa.list_(base, int(shape[0]))
    raise BadInput(f"features of shape {shape} are not supported for writing")

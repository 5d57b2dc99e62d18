"""Reading a LeRobot v3.0 dataset: metadata, per-frame columns without video, frames on demand."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tacodata.dataset import layout
from tacodata.dataset.layout import read_json, read_parquet, sidecar_path
from tacodata.dataset.lineage import read_lineage
from tacodata.errors import BadInput, MissingColumn, MissingSidecar
from tacodata.stats import Stats


def arrow_to_numpy(col: pa.ChunkedArray | pa.Array, shape: tuple[int, ...], where: str) -> np.ndarray:
    """A parquet column as (N,) for shape (1,) features, else (N, *shape); no per-row Python."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if arr.null_count:
        raise BadInput(f"{where}: {arr.null_count} missing values")
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        flat = pc.list_flatten(arr)
        while pa.types.is_list(flat.type) or pa.types.is_fixed_size_list(flat.type):
            flat = pc.list_flatten(flat)
        values = flat.to_numpy(zero_copy_only=False)
        size = int(np.prod(shape))
        if values.size != len(arr) * size:
            raise BadInput(f"{where}: expected {size} values per frame (shape {list(shape)}), "
                            f"got {values.size} for {len(arr)} frames")
        return values.reshape((len(arr), *shape))
    if tuple(shape) not in ((1,), ()):
        raise BadInput(f"{where}: expected shape {list(shape)} per frame, got scalars")
    return arr.to_numpy(zero_copy_only=False)


class Dataset:
    """One version of a dataset on disk. Cheap to open: columns and frames load when asked."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self.info = layout.load_info(self.root)
        self._episode_table = layout.load_episode_table(self.root)
        self.tasks = layout.load_tasks(self.root)
        self._columns: dict[str, np.ndarray] = {}
        self._check_episodes()

    # ---- metadata -------------------------------------------------------------------------
    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def camera_keys(self) -> list[str]:
        return layout.video_keys(self.info)

    @property
    def num_episodes(self) -> int:
        return self._episode_table.num_rows

    @property
    def num_frames(self) -> int:
        return int(self.lengths.sum())

    @cached_property
    def episodes(self) -> pa.Table:
        """meta/episodes rows without the ``stats/*`` columns (lerobot drops them too)."""
        keep = [c for c in self._episode_table.column_names if not c.startswith("stats/")]
        return self._episode_table.select(keep)

    @property
    def episode_table(self) -> pa.Table:
        """meta/episodes rows with every column, stats included (for writers)."""
        return self._episode_table

    @cached_property
    def episode_index(self) -> np.ndarray:
        return self._episode_table["episode_index"].to_numpy()

    @cached_property
    def lengths(self) -> np.ndarray:
        return self._episode_table["length"].to_numpy().astype(np.int64)

    @cached_property
    def from_index(self) -> np.ndarray:
        return self._episode_table["dataset_from_index"].to_numpy().astype(np.int64)

    @cached_property
    def to_index(self) -> np.ndarray:
        return self._episode_table["dataset_to_index"].to_numpy().astype(np.int64)

    def episode_task(self, episode: int) -> str:
        tasks = self._episode_table["tasks"][self._row(episode)].as_py()
        return tasks[0] if tasks else ""

    def _check_episodes(self) -> None:
        where = self.root / layout.EPISODES_DIR
        n = self.num_episodes
        if n != int(self.info["total_episodes"]):
            raise BadInput(f"{where}: {n} episodes, info.json says {self.info['total_episodes']}")
        if not np.array_equal(self.episode_index, np.arange(n)):
            raise BadInput(f"{where}: episode_index must be 0..{n - 1} without gaps")
        if (self.lengths <= 0).any():
            bad = int(self.episode_index[np.argmax(self.lengths <= 0)])
            raise BadInput(f"{where}: episode {bad} has no frames")
        starts = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        if not (np.array_equal(self.from_index, starts)
                and np.array_equal(self.to_index, starts + self.lengths)):
            raise BadInput(f"{where}: dataset_from_index/to_index do not follow the lengths")
        if self.num_frames != int(self.info["total_frames"]):
            raise BadInput(f"{where}: {self.num_frames} frames, info.json says {self.info['total_frames']}")

    def _row(self, episode: int) -> int:
        if not 0 <= episode < self.num_episodes:
            raise BadInput(f"{self.root}: no episode {episode} (dataset has {self.num_episodes})")
        return int(episode)

    def episode_slice(self, episode: int) -> slice:
        """Rows of ``episode`` in the global frame order of :meth:`column`."""
        row = self._row(episode)
        return slice(int(self.from_index[row]), int(self.to_index[row]))

    def frame_episode(self) -> np.ndarray:
        """Episode of every frame, (N,) int64, in global order."""
        return np.repeat(self.episode_index, self.lengths)

    # ---- per-frame columns ----------------------------------------------------------------
    @cached_property
    def data_files(self) -> list[Path]:
        pairs = sorted(set(zip(self._episode_table["data/chunk_index"].to_pylist(),
                               self._episode_table["data/file_index"].to_pylist(), strict=True)))
        return [self.root / layout.data_file(self.info, c, f) for c, f in pairs]

    def column(self, name: str) -> np.ndarray:
        """All frames of a non-video feature in global ``index`` order: (N,) or (N, *shape)."""
        if name in self._columns:
            return self._columns[name]
        feat = self.features.get(name)
        if feat is None:
            raise MissingColumn(f"{self.root}: no feature {name!r} (has: {', '.join(self.features)})")
        if feat["dtype"] in ("video", "image"):
            raise BadInput(f"{self.root}: {name!r} is a {feat['dtype']} feature; use frames()")
        parts, index = [], []
        for path in self.data_files:
            table = read_parquet(path, columns=[name, "index"] if name != "index" else ["index"])
            if name not in table.column_names:
                raise MissingColumn(f"{path}: missing column {name!r} declared in info.json")
            parts.append(arrow_to_numpy(table[name], tuple(feat["shape"]), f"{path}:{name}"))
            index.append(table["index"].to_numpy())
        values = np.concatenate(parts) if parts else np.zeros((0,))
        idx = np.concatenate(index)
        if len(idx) != self.num_frames:
            raise BadInput(f"{self.root / 'data'}: {len(idx)} rows, the episodes hold {self.num_frames}")
        if not np.array_equal(idx, np.arange(len(idx))):
            order = np.argsort(idx, kind="stable")
            if not np.array_equal(idx[order], np.arange(len(idx))):
                raise BadInput(f"{self.root / 'data'}: the index column is not 0..{len(idx) - 1}")
            values = values[order]
        self._columns[name] = values
        return values

    def check(self) -> Dataset:
        """Verify, without reading any data pages, that every data file is readable parquet
        holding each declared feature with its declared type and shape, that the row counts
        match the episodes, and that every referenced video file exists."""
        from tacodata.dataset.check import check

        check(self)
        return self

    def require(self, *names: str) -> None:
        """Fail with a clear error when features a stage needs are absent."""
        missing = [n for n in names if n not in self.features]
        if missing:
            raise MissingColumn(f"{self.root}: missing feature(s) {', '.join(missing)}")

    def episode_columns(self, episode: int, names: list[str]) -> dict[str, np.ndarray]:
        sl = self.episode_slice(episode)
        return {n: self.column(n)[sl] for n in names}

    # ---- video ----------------------------------------------------------------------------
    def video_file(self, camera: str, episode: int) -> tuple[Path, float, float]:
        """(mp4 file, from_timestamp, to_timestamp) of one episode of one camera."""
        if camera not in self.camera_keys:
            raise BadInput(f"{self.root}: no camera {camera!r} (has: {', '.join(self.camera_keys) or 'none'})")
        row = self._row(episode)
        chunk, file = self._video_files(camera)[row]
        t = self._episode_table
        start = float(t[f"videos/{camera}/from_timestamp"][row].as_py())
        stop = float(t[f"videos/{camera}/to_timestamp"][row].as_py())
        return self.root / layout.video_file(self.info, camera, int(chunk), int(file)), start, stop

    video_path = video_file  # the earlier name

    def _video_files(self, camera: str) -> np.ndarray:
        """(E, 2) (chunk, file) of each episode's mp4 for ``camera``."""
        t = self._episode_table
        return np.stack([t[f"videos/{camera}/chunk_index"].to_numpy(),
                         t[f"videos/{camera}/file_index"].to_numpy()], axis=1).astype(np.int64)

    def video_file_episodes(self, camera: str, episode: int) -> list[int]:
        """The episodes stored in the same mp4 file as ``episode`` of ``camera`` (itself included)."""
        self.video_file(camera, episode)  # checks camera and episode
        files = self._video_files(camera)
        return np.flatnonzero((files == files[episode]).all(axis=1)).tolist()

    def frames(self, episode: int, camera: str | None = None) -> np.ndarray:
        """Decode one episode of one camera (default: the first) as (L, H, W, 3) uint8."""
        from tacodata.dataset.video import decode_range

        camera = camera or (self.camera_keys[0] if self.camera_keys else None)
        if camera is None:
            raise BadInput(f"{self.root}: the dataset has no camera")
        path, start, stop = self.video_file(camera, episode)
        if not path.is_file():
            raise BadInput(f"{path}: video file missing")
        out = decode_range(path, start, stop, self.fps)
        length = int(self.lengths[self._row(episode)])
        if len(out) != length:
            raise BadInput(f"{path}: episode {episode} decodes to {len(out)} frames, expected {length}")
        return out

    # ---- tacodata sidecars ----------------------------------------------------------------
    def sidecar_path(self, name: str) -> Path:
        """Where sidecar ``name`` lives: ``meta/tacodata/<name>`` (``.parquet`` added when the
        name has no suffix: ``"episodes"``, ``"anchors"``, ``"verdicts"``; ``"robot.json"`` as is)."""
        return sidecar_path(self.root, name)

    def sidecar(self, name: str) -> pa.Table | None:
        """The parquet sidecar ``name`` (e.g. ``"anchors"``) if present."""
        path = self.sidecar_path(name)
        return read_parquet(path) if path.is_file() else None

    def sidecar_problem(self) -> str | None:
        """What is wrong with the episodes sidecar's rows, in one line, or None when there is
        one row per episode (bad values in those rows are errors of :attr:`episodes_sidecar`).

        The sidecar is missing when another tool rewrote the dataset (lerobot-edit-dataset, for
        one, drops ``meta/tacodata/``) or when lerobot recorded it; its rows stop matching the
        episodes when episodes were removed or added without it.
        """
        path = self.sidecar_path("episodes")
        fix = ("make such edits with tacodata, which carries meta/tacodata/ along, or rebuild the sidecar "
               "with `tacodata annotate --keyframes FILE`")
        if not path.is_file():
            ours = self.sidecar_path("lineage.json").is_file()
            how = ("another tool rewrote this tacodata version without it" if ours
                   else "not written by tacodata, or meta/tacodata/ was dropped")
            return (f"{path} is missing ({how}; lerobot-edit-dataset drops it), so every episode reads as "
                    f"source 'rollout', outcome 'unknown'; {fix}")
        table = read_parquet(path, columns=None)
        if "episode_index" not in table.column_names:
            return None  # a malformed sidecar: episodes_sidecar says what is missing
        idx = np.sort(table["episode_index"].to_numpy(zero_copy_only=False))
        if not np.array_equal(idx, np.arange(self.num_episodes)):
            return (f"{path}: needs one row per episode 0..{self.num_episodes - 1}, has {table.num_rows} rows "
                    f"(the episodes changed without the sidecar, e.g. through lerobot-edit-dataset); {fix}")
        return None

    def require_sidecar(self, stage: str, name: str = "episodes") -> pa.Table:
        """The sidecar ``name`` that ``stage`` needs; MissingSidecar (one line: what is wrong
        and how to fix it) when it is absent or, for the episodes sidecar, does not match the
        episodes."""
        if name == "episodes":
            problem = self.sidecar_problem()
            if problem:
                raise MissingSidecar(f"{stage} needs the episodes sidecar: {problem}")
            return self.episodes_sidecar
        table = self.sidecar(name)
        if table is None:
            raise MissingSidecar(f"{stage} needs {self.sidecar_path(name)}, which is missing; "
                                 f"run the stage that writes it first (or on the original dataset)")
        return table

    @cached_property
    def episodes_sidecar(self) -> pa.Table:
        """The episodes sidecar, or the neutral default (rollout, unknown) when it is missing."""
        from tacodata.dataset.sidecar import default_episodes, validate_episodes

        table = self.sidecar("episodes")
        if table is None:
            return default_episodes(self.num_episodes)
        return validate_episodes(table, self.num_episodes, self.sidecar_path("episodes"))

    @property
    def robot(self) -> dict | None:
        path = self.sidecar_path("robot.json")
        return read_json(path) if path.is_file() else None

    @property
    def lineage(self) -> dict | None:
        return read_lineage(self.root)

    @property
    def stats(self) -> Stats | None:
        """What the stage that made this version did (counts, drop reasons), from lineage.json;
        None for a version no tacodata stage wrote, or one written before stats were recorded."""
        doc = (self.lineage or {}).get("stats")
        return Stats.from_dict(doc) if doc is not None else None

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, episodes={self.num_episodes}, frames={self.num_frames})"


def open(path: Path | str) -> Dataset:  # noqa: A001 - the natural name for this entry point
    """Open a LeRobot v3.0 dataset directory (with or without tacodata sidecars)."""
    return Dataset(path)

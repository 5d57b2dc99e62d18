"""Fixtures: small synthetic visuo-tactile datasets written by lerobot's own writer."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def make_lerobot_dataset(root: Path, n_demos: int = 2, n_rollouts: int = 3, *, length: int = 20,
                         size: int = 32, seed: int = 0, extra_task: bool = True) -> Path:
    """Write a dataset with ``LeRobotDataset.create/add_frame/save_episode/finalize``.

    Returns ``root``. The episodes sidecar (ground-truth keyframes, outcome, onset) is written
    with tacodata's sidecar helper, as a user's conversion script would.
    """
    import numpy as np
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tacodata import synthetic
    from tacodata._quiet import quiet_video_stack
    from tacodata.dataset.layout import write_json
    from tacodata.dataset.sidecar import rows_to_table

    quiet_video_stack()
    feats = synthetic.features(size)
    feats = {k: {**v, "shape": tuple(v["shape"])} for k, v in feats.items()}
    ds = LeRobotDataset.create("test/synthetic", fps=10, features=feats, root=root, robot_type="fr3")
    rows = []
    for i, (cols, task, side) in enumerate(synthetic.episodes(n_demos, n_rollouts, length=length,
                                                              size=size, seed=seed)):
        if extra_task and i % 2:
            task = "a second task"
        for t in range(length):
            ds.add_frame({**{k: np.asarray(v[t]) for k, v in cols.items()}, "task": task})
        ds.save_episode()
        rows.append({"episode_index": i, **side})
    ds.finalize()
    (root / "meta" / "tacodata").mkdir(parents=True, exist_ok=True)
    pq.write_table(rows_to_table(rows), root / "meta" / "tacodata" / "episodes.parquet")
    write_json(root / "meta" / "tacodata" / "robot.json", synthetic.ROBOT_JSON)
    return root


@pytest.fixture(scope="session")
def lerobot_ds(tmp_path_factory) -> Path:
    """A 5-episode dataset recorded by lerobot (read-only: tests must not modify it)."""
    return make_lerobot_dataset(tmp_path_factory.mktemp("lerobot") / "ds")


def tree_digest(root: Path) -> str:
    """A hash of every path and byte under ``root``, to prove an input was not touched."""
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def load_lerobot(root: Path, **kwargs):
    """Load a dataset with lerobot's own loader, offline, decoding with what works here."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tacodata._quiet import video_backend

    return LeRobotDataset("test/out", root=root, video_backend=video_backend(), **kwargs)


def cli(*args, cwd=None, env=None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``tacodata ARGS...`` in a fresh process, offline, as a user would."""
    full = {**os.environ, "HF_HUB_OFFLINE": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "tacodata.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, env=full, timeout=timeout)


def assert_user_error(res, *needles) -> None:
    """CONTRACT §5: exit status 2, one stderr line starting with ``error:``, no traceback."""
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.stderr + res.stdout
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])

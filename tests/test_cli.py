"""The CLI on good and bad input (CONTRACT §5): exit 2, one error line, nothing written."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from .conftest import assert_user_error, tree_digest
from .conftest import cli as run


def test_info_and_log(lerobot_ds):
    res = run("info", lerobot_ds, "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["episodes"] == 5 and summary["frames"] == 100
    assert summary["sources"] == {"demo": 2, "rollout": 3}
    assert summary["features"]["observation.tactile"]["shape"] == [12]
    assert res.stderr == ""
    res = run("log", lerobot_ds)
    assert res.returncode == 0 and "first version" in res.stdout


def test_help_is_quiet_and_lists_commands():
    res = run("--help")
    assert res.returncode == 0
    for cmd in ("demo", "info", "log"):
        assert cmd in res.stdout
    assert res.stderr == ""


def test_sim_help_names_every_registered_task():
    """The help's task list is written out (the CLI does not import the simulator to build it), so
    a newly registered task must be added to it."""
    from tacodata.sim.tasks import REGISTRY

    res = run("sim", "--help", env={"COLUMNS": "400"})
    assert res.returncode == 0, res.stderr
    missing = [t for t in REGISTRY if t not in res.stdout]
    assert not missing, f"sim --help does not name {missing}"


@pytest.fixture
def broken(tmp_path, lerobot_ds):
    """A fresh copy of the lerobot dataset to break."""
    def make(name):
        dst = tmp_path / name
        shutil.copytree(lerobot_ds, dst)
        return dst
    return make


def test_not_a_dataset(tmp_path):
    (tmp_path / "empty").mkdir()
    assert_user_error(run("info", tmp_path / "empty"), "not a LeRobot dataset")
    assert_user_error(run("info", tmp_path / "nope"), "no such directory")


def test_other_codebase_version(broken):
    root = broken("v21")
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta/info.json").write_text(json.dumps(info))
    assert_user_error(run("info", root), "v2.1", "convert")


def test_truncated_parquet(broken):
    root = broken("trunc")
    path = root / "data/chunk-000/file-000.parquet"
    path.write_bytes(path.read_bytes()[:200])
    assert_user_error(run("info", root), "file-000.parquet", "unreadable parquet")
    root = broken("trunc-meta")
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    path.write_bytes(path.read_bytes()[:-50])
    assert_user_error(run("info", root), "episodes", "unreadable parquet")


def test_missing_feature_and_wrong_shape(broken):
    root = broken("missing")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.force"] = {"dtype": "float32", "shape": [6], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    assert_user_error(run("info", root), "missing column 'observation.force'")
    root = broken("shape")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.tactile"]["shape"] = [6]
    (root / "meta/info.json").write_text(json.dumps(info))
    assert_user_error(run("info", root), "observation.tactile", "shape [6]")


def test_malformed_info_json(broken):
    root = broken("json")
    (root / "meta/info.json").write_text("{not json")
    assert_user_error(run("info", root), "info.json", "not valid JSON")


def test_bad_sidecar(broken):
    root = broken("side")
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = root / "meta/tacodata/episodes.parquet"
    table = pq.read_table(path)
    table = table.set_column(table.column_names.index("source"), "source",
                             pa.array(["demo", "demo", "teleop", "rollout", "rollout"]))
    pq.write_table(table, path)
    assert_user_error(run("info", root), "episode 2", "teleop")


def test_demo_refuses_existing_output(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    before = tree_digest(tmp_path / "out")
    assert_user_error(run("demo", "--quick", "-o", tmp_path / "out"), "already exists")
    assert tree_digest(tmp_path / "out") == before


def test_usage_error_is_one_line():
    res = run("info")
    assert res.returncode == 2 and res.stderr.startswith("error: ")


def test_imports_and_lerobot_loading_are_quiet(lerobot_ds):
    """No torchcodec traceback or library warning where system FFmpeg is missing."""
    code = (
        "import tacodata, tacodata.dataset as td, tacodata.cli\n"
        "from tacodata._quiet import quiet_video_stack\n"
        "quiet_video_stack()\n"
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
        f"ds = LeRobotDataset('x/y', root={str(lerobot_ds)!r})\n"
        "print(ds[3]['observation.images.front'].shape)\n"
        f"print(td.open({str(lerobot_ds)!r}).frames(0).shape)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert res.returncode == 0, res.stderr
    assert "torch.Size([3, 32, 32])" in res.stdout
    assert res.stderr == "", res.stderr

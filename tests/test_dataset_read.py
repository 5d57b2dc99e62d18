"""Reading: tacodata.dataset sees what lerobot wrote, exactly."""

from __future__ import annotations

import numpy as np
import pytest

import tacodata.dataset as td
from tacodata.errors import TacoError

from .conftest import load_lerobot


def test_metadata_matches_lerobot(lerobot_ds):
    ds = td.open(lerobot_ds)
    lr = load_lerobot(lerobot_ds)
    assert ds.fps == lr.meta.fps == 10
    assert ds.num_episodes == lr.meta.total_episodes == 5
    assert ds.num_frames == lr.meta.total_frames == len(lr)
    assert ds.camera_keys == ["observation.images.front"]
    assert list(ds.lengths) == [20] * 5
    assert ds.tasks == list(lr.meta.tasks.index)
    assert [ds.episode_task(i) for i in range(5)] == [lr.meta.episodes[i]["tasks"][0] for i in range(5)]
    assert ds.episode_slice(2) == slice(40, 60)


def test_columns_equal_lerobot_items(lerobot_ds):
    ds = td.open(lerobot_ds)
    lr = load_lerobot(lerobot_ds)
    tactile = ds.column("observation.tactile")
    assert tactile.shape == (100, 12) and tactile.dtype == np.float32
    for i in (0, 37, 99):
        item = lr[i]
        np.testing.assert_array_equal(tactile[i], item["observation.tactile"].numpy())
        np.testing.assert_array_equal(ds.column("action")[i], item["action"].numpy())
        assert ds.column("episode_index")[i] == int(item["episode_index"])


def test_frames_equal_lerobot_decoding(lerobot_ds):
    ds = td.open(lerobot_ds)
    lr = load_lerobot(lerobot_ds)
    frames = ds.frames(3)
    assert frames.shape == (20, 32, 32, 3) and frames.dtype == np.uint8
    start = ds.episode_slice(3).start
    for t in (0, 9, 19):
        theirs = (lr[start + t]["observation.images.front"].numpy().transpose(1, 2, 0) * 255).round()
        assert np.abs(theirs - frames[t]).max() <= 1


def test_sidecars(lerobot_ds):
    ds = td.open(lerobot_ds)
    side = ds.episodes_sidecar
    assert side["source"].to_pylist() == ["demo", "demo", "rollout", "rollout", "rollout"]
    assert set(side["outcome"].to_pylist()) <= {"success", "failure"}
    assert ds.robot["action_space"] == "delta_ee"
    assert ds.lineage is None
    assert ds.sidecar("anchors") is None


def test_check_accepts_lerobot_output(lerobot_ds):
    assert td.open(lerobot_ds).check().num_frames == 100


def test_unknown_column_and_episode_are_clear_errors(lerobot_ds):
    ds = td.open(lerobot_ds)
    with pytest.raises(TacoError, match="no feature 'progress'"):
        ds.column("progress")
    with pytest.raises(TacoError, match="no episode 9"):
        ds.frames(9)


# ---- the layer's public face ----------------------------------------------------------------------
def test_is_dataset_sidecar_paths_and_video_file(lerobot_ds, tmp_path):
    ds = td.open(lerobot_ds)
    assert td.is_dataset(lerobot_ds) and not td.is_dataset(tmp_path) and not td.is_dataset(tmp_path / "nope")
    assert ds.sidecar_path("episodes") == td.sidecar_path(lerobot_ds, "episodes")
    assert ds.sidecar_path("episodes").is_file() and ds.sidecar_path("robot.json").is_file()
    assert ds.sidecar_path("anchors").name == "anchors.parquet" and not ds.sidecar_path("anchors").exists()
    with pytest.raises(TacoError, match="not a sidecar name"):
        ds.sidecar_path("../info.json")
    assert (lerobot_ds / td.meta_rel("info.json")).is_file()  # meta_rel names files beside info.json
    with pytest.raises(TacoError, match="not a file name"):
        td.meta_rel("x/y.parquet")
    path, start, stop = ds.video_file("observation.images.front", 3)
    assert path.is_file() and path.suffix == ".mp4"
    assert stop - start == pytest.approx(20 / ds.fps)  # the episode's 20 frames at 10 fps
    # lerobot packs the 5 episodes into one file: every episode shares it.
    assert ds.video_file_episodes("observation.images.front", 3) == [0, 1, 2, 3, 4]
    with pytest.raises(TacoError, match="no camera 'wrist'"):
        ds.video_file("wrist", 0)


def test_lineage_parent_resolves_stored_then_beside(lerobot_ds, tmp_path):
    import shutil

    src = td.open(lerobot_ds)
    assert td.lineage_parent(src) is None  # no lineage: the first version
    a = td.with_columns(src, {"p": np.zeros(100, np.float32)}, tmp_path / "tree" / "a", stage="t")
    b = td.with_columns(a, {"q": np.ones(100, np.float32)}, tmp_path / "tree" / "b", stage="t")
    assert td.lineage_parent(b) == a.root.resolve() and td.lineage_parent(b.root) == a.root.resolve()
    shutil.move(tmp_path / "tree", tmp_path / "moved")  # the stored path now points nowhere
    assert td.lineage_parent(tmp_path / "moved" / "b") == tmp_path / "moved" / "a"
    shutil.rmtree(tmp_path / "moved" / "a")
    assert td.lineage_parent(tmp_path / "moved" / "b") is None


def test_typed_errors_are_taco_errors(lerobot_ds, tmp_path):
    from tacodata.errors import BadInput, MissingColumn, NothingKept, OutputExists

    ds = td.open(lerobot_ds)
    with pytest.raises(MissingColumn):
        ds.column("progress")
    with pytest.raises(MissingColumn):
        ds.require("progress")
    with pytest.raises(OutputExists):
        td.with_columns(ds, {"p": np.zeros(100, np.float32)}, lerobot_ds, stage="t")
    with pytest.raises(NothingKept) as info:
        td.select_episodes(ds, [], tmp_path / "x", stage="t")
    assert info.value.reasons == {}
    with pytest.raises(BadInput):
        td.open(tmp_path)
    assert all(issubclass(e, TacoError) for e in (BadInput, MissingColumn, NothingKept, OutputExists))
    assert NothingKept("none", {"low gain": 3}).reasons == {"low gain": 3}


def _run_info(root):
    import json
    import os
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "tacodata.cli", "info", str(root), "--json"], capture_output=True,
                         text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"}, timeout=300)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_sidecar_integrity_after_lerobot_edit(lerobot_ds, tmp_path):
    """lerobot's own episode deletion (what lerobot-edit-dataset runs) leaves tacodata's episodes
    sidecar behind or stale: require_sidecar names the problem, info warns instead of failing."""
    import shutil

    from lerobot.datasets.dataset_tools import delete_episodes

    from tacodata.errors import MissingSidecar

    from .conftest import load_lerobot

    ds = td.open(lerobot_ds)
    assert ds.sidecar_problem() is None
    assert ds.require_sidecar("anchor").num_rows == 5
    assert _run_info(lerobot_ds)["warnings"] == []

    delete_episodes(load_lerobot(lerobot_ds), [0], output_dir=tmp_path / "edited", repo_id="x/edited")
    edited = td.open(tmp_path / "edited")
    assert edited.num_episodes == 4
    problem = edited.sidecar_problem()
    assert problem and "episodes.parquet" in problem and "lerobot-edit-dataset" in problem
    with pytest.raises(MissingSidecar, match="anchor needs the episodes sidecar") as err:
        edited.require_sidecar("anchor")
    assert "\n" not in str(err.value)
    with pytest.raises(MissingSidecar, match="anchors.parquet"):
        ds.require_sidecar("imagine", "anchors")
    summary = _run_info(tmp_path / "edited")
    assert summary["episodes"] == 4 and len(summary["warnings"]) == 1

    # A sidecar kept while the episodes changed: rows no longer match.
    stale = tmp_path / "stale"
    shutil.copytree(tmp_path / "edited", stale)
    shutil.copytree(lerobot_ds / "meta" / "tacodata", stale / "meta" / "tacodata", dirs_exist_ok=True)
    with pytest.raises(MissingSidecar, match="one row per episode 0..3"):
        td.open(stale).require_sidecar("annotate")
    assert "one row per episode" in _run_info(stale)["warnings"][0]

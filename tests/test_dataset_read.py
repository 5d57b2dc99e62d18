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

"""Trainer sidecars: RLinf's advantages parquet and SARM's progress parquet."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq

import tacodata.dataset as td

from .conftest import assert_user_error, load_lerobot, tree_digest
from .conftest import cli as run


def _labelled(tmp_path, lerobot_ds):
    src = td.open(lerobot_ds)
    p = np.tile(np.linspace(0, 1, 20, dtype=np.float32), 5)
    p[70:80] *= -1
    y = (np.arange(100) % 3 != 0).astype(np.int64)
    return td.with_columns(src, {"progress": p, "progress_pred": p * 0.9, "advantage": y}, tmp_path / "lab",
                           stage="label")


def test_rlinf_and_sarm(tmp_path, lerobot_ds):
    lab = _labelled(tmp_path, lerobot_ds)
    before = tree_digest(lab.root)
    res = run("export", lab.root, "--format", "rlinf", "--tag", "iter1", "-o", tmp_path / "rl")
    assert res.returncode == 0, res.stderr
    t = pq.read_table(tmp_path / "rl/meta/advantages_iter1.parquet")
    assert t.schema.field("advantage").type == "bool"
    rows = t.to_pylist()
    assert len(rows) == 100 and rows[21]["episode_index"] == 1 and rows[21]["frame_index"] == 1
    np.testing.assert_array_equal(t["advantage"].to_numpy(zero_copy_only=False), lab.column("advantage") == 1)
    np.testing.assert_allclose(t["value_current"].to_numpy(), lab.column("progress_pred"))
    assert len(load_lerobot(tmp_path / "rl")) == 100  # still a dataset lerobot loads

    res = run("export", lab.root, "--format", "sarm", "-o", tmp_path / "sa")
    assert res.returncode == 0, res.stderr
    s = pq.read_table(tmp_path / "sa/sarm_progress.parquet")
    assert s.column_names == ["index", "episode_index", "frame_index", "progress_sparse", "progress_dense"]
    np.testing.assert_allclose(s["progress_sparse"].to_numpy(), np.abs(lab.column("progress")))
    assert (s["progress_sparse"].to_numpy() >= 0).all() and np.isnan(s["progress_dense"].to_numpy()).all()
    assert tree_digest(lab.root) == before
    assert td.open(tmp_path / "sa").lineage["parents"][0]["id"] == lab.lineage["id"]


def test_label_exports_need_their_columns(tmp_path, lerobot_ds):
    assert_user_error(run("export", lerobot_ds, "--format", "rlinf", "-o", tmp_path / "x"), "advantage")
    assert_user_error(run("export", lerobot_ds, "--format", "sarm", "-o", tmp_path / "x"), "progress")
    assert_user_error(run("export", lerobot_ds, "--format", "csv", "-o", tmp_path / "x"), "csv")
    assert not (tmp_path / "x").exists()

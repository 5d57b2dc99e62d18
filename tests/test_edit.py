"""select, split and merge keep sidecars and lineage; lerobot's own editor drops them, and every
stage that needs the sidecar then says so."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tacodata.dataset as td

from .conftest import assert_user_error, load_lerobot, tree_digest
from .conftest import cli as run


def test_select_by_source_and_outcome_keeps_the_sidecar(lerobot_ds, tmp_path):
    before = tree_digest(lerobot_ds)
    res = run("select", lerobot_ds, "-o", tmp_path / "fail", "--source", "rollout", "--outcome", "failure")
    assert res.returncode == 0, res.stderr
    src, out = td.open(lerobot_ds), td.open(tmp_path / "fail")
    want = [r["episode_index"] for r in src.episodes_sidecar.to_pylist()
            if r["source"] == "rollout" and r["outcome"] == "failure"]
    assert want and out.num_episodes == len(want)
    side = out.episodes_sidecar.to_pylist()
    assert {r["outcome"] for r in side} == {"failure"} and [r["episode_index"] for r in side] == list(range(len(want)))
    for new, old in enumerate(want):
        np.testing.assert_array_equal(out.column("observation.tactile")[out.episode_slice(new)],
                                      src.column("observation.tactile")[src.episode_slice(old)])
        assert side[new]["keyframes"] == src.episodes_sidecar.to_pylist()[old]["keyframes"]
    assert out.lineage["stage"] == "select" and td.lineage_parent(out) == Path(lerobot_ds)
    assert tree_digest(lerobot_ds) == before
    load_lerobot(out.root)


def test_split_is_stratified_and_merge_restores_every_episode(lerobot_ds, tmp_path):
    res = run("split", lerobot_ds, "-o", tmp_path / "parts", "--val", "0.4", "--seed", "1")
    assert res.returncode == 0, res.stderr
    train, val = td.open(tmp_path / "parts/train"), td.open(tmp_path / "parts/val")
    src = td.open(lerobot_ds)
    assert train.num_episodes + val.num_episodes == src.num_episodes and val.num_episodes >= 1
    # each (source, outcome) group with two or more episodes is on both sides
    groups = {}
    for r in src.episodes_sidecar.to_pylist():
        groups.setdefault((r["source"], r["outcome"]), 0)
        groups[(r["source"], r["outcome"])] += 1
    for part in (train, val):
        have = {(r["source"], r["outcome"]) for r in part.episodes_sidecar.to_pylist()}
        assert {g for g, n in groups.items() if n >= 2} <= have
    res = run("merge", tmp_path / "parts/train", tmp_path / "parts/val", "-o", tmp_path / "merged")
    assert res.returncode == 0, res.stderr
    merged = td.open(tmp_path / "merged")
    assert merged.num_episodes == src.num_episodes and merged.num_frames == src.num_frames
    got = sorted(map(tuple, merged.column("observation.tactile").round(5).tolist()))
    assert got == sorted(map(tuple, src.column("observation.tactile").round(5).tolist()))
    assert [p["path"] for p in merged.lineage["parents"]] == [str(tmp_path / "parts/train"),
                                                              str(tmp_path / "parts/val")]
    load_lerobot(merged.root)


def test_edit_errors(lerobot_ds, tmp_path):
    assert_user_error(run("select", lerobot_ds, "-o", tmp_path / "a", "--episodes", "1,99"), "episode 99")
    assert_user_error(run("select", lerobot_ds, "-o", tmp_path / "a", "--episodes", "3-1"), "range")
    assert_user_error(run("select", lerobot_ds, "-o", tmp_path / "a", "--source", "imagined"), "no episode matches")
    assert_user_error(run("split", lerobot_ds, "-o", tmp_path / "a", "--val", "1.5"), "--val")
    assert_user_error(run("merge", lerobot_ds, "-o", tmp_path / "a"), "at least two")
    assert not (tmp_path / "a").exists()


def test_an_output_inside_its_input_is_refused(tmp_path):
    """`annotate IN -o IN/sub` used to succeed and write the new version inside its input."""
    from .conftest import make_lerobot_dataset

    src = make_lerobot_dataset(tmp_path / "ds", 1, 1, length=10)
    before = tree_digest(src)
    assert_user_error(run("annotate", src, "-o", src / "sub"), "inside")
    assert_user_error(run("select", src, "-o", src / "meta" / "x", "--episodes", "0"), "inside")
    assert tree_digest(src) == before


def test_after_lerobot_edit_dataset_stages_refuse_and_info_warns(lerobot_ds, tmp_path):
    """lerobot-edit-dataset delete_episodes keeps the frames but drops meta/tacodata/."""
    exe = Path(sys.executable).parent / "lerobot-edit-dataset"
    out = tmp_path / "edited"
    cmd = [str(exe), "--repo_id", "test/synthetic", "--root", str(lerobot_ds), "--new_repo_id", "test/edited",
           "--new_root", str(out), "--operation.type", "delete_episodes", "--operation.episode_indices", "[0]",
           "--push_to_hub", "false"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    if res.returncode != 0 and "unrecognized arguments" in res.stderr:
        pytest.fail(f"lerobot-edit-dataset's CLI changed: {res.stderr[-500:]}")
    assert res.returncode == 0, res.stderr[-2000:]
    edited = td.open(out)
    assert edited.num_episodes == td.open(lerobot_ds).num_episodes - 1
    info = run("info", out)
    assert info.returncode == 0 and "warning" in (info.stdout + info.stderr).lower()
    assert_user_error(run("annotate", out, "-o", tmp_path / "ann"), "sidecar")
    assert_user_error(run("select", out, "-o", tmp_path / "sel", "--episodes", "0"), "sidecar")

"""Writing new versions: lerobot loads every kind, values and stats are exact, inputs untouched."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest

import tacodata.dataset as td
from tacodata import synthetic
from tacodata.dataset import layout
from tacodata.errors import TacoError

from .conftest import load_lerobot, tree_digest


def _stats(root):
    return json.loads((root / "meta" / "stats.json").read_text())


def _episode_meta(root):
    return pq.read_table(sorted((root / "meta" / "episodes").glob("*/*.parquet"))[-1]).to_pylist()


def _inode(path):
    return os.stat(path).st_ino


def _smooth_episode(rng, length, size, task="new task", **side):
    cols, _, sd = next(synthetic.episodes(1, 0, length=length, size=size, seed=int(rng.integers(1e6))))
    return td.Episode(cols, task, {**sd, **side})


# ---- with_columns ---------------------------------------------------------------------------------
def test_with_columns_loads_in_lerobot_with_exact_stats(lerobot_ds, tmp_path):
    before = tree_digest(lerobot_ds)
    src = td.open(lerobot_ds)
    rng = np.random.default_rng(0)
    progress = rng.uniform(-1, 1, src.num_frames).astype(np.float32)
    flags = rng.integers(0, 2, src.num_frames).astype(np.int64)
    out = td.with_columns(src, {"progress": progress, "advantage": flags}, tmp_path / "v1", stage="test",
                          params={"k": 1})
    assert tree_digest(lerobot_ds) == before

    lr = load_lerobot(out.root)
    for i in (0, 55, 99):
        assert float(lr[i]["progress"]) == pytest.approx(float(progress[i]))
        assert int(lr[i]["advantage"]) == flags[i]
    assert out.features["progress"] == {"dtype": "float32", "shape": [1], "names": None}
    assert out.features["advantage"]["dtype"] == "int64"

    st = _stats(out.root)["progress"]
    assert st["count"] == [100]
    assert st["mean"][0] == pytest.approx(progress.astype(np.float64).mean())
    assert st["std"][0] == pytest.approx(progress.astype(np.float64).std())
    assert st["q10"][0] == pytest.approx(np.quantile(progress.astype(np.float64), 0.10))
    assert st["min"][0] == pytest.approx(progress.min()) and st["max"][0] == pytest.approx(progress.max())
    rows = pq.read_table(lerobot_ds / "meta/episodes/chunk-000/file-000.parquet")  # original untouched
    assert "stats/progress/mean" not in rows.column_names
    meta = pq.read_table(out.root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for ep in range(5):
        seg = progress[ep * 20:(ep + 1) * 20].astype(np.float64)
        assert meta[ep]["stats/progress/mean"][0] == pytest.approx(seg.mean())
        assert meta[ep]["stats/progress/q50"][0] == pytest.approx(np.median(seg))
        assert meta[ep]["stats/progress/count"] == [20]

    # unchanged video is hard-linked, not copied or re-encoded
    mp4 = "videos/observation.images.front/chunk-000/file-000.mp4"
    assert _inode(out.root / mp4) == _inode(lerobot_ds / mp4)
    lineage = out.lineage
    assert lineage["stage"] == "test" and lineage["params"] == {"k": 1}
    assert lineage["parents"][0]["path"] == str(lerobot_ds.resolve())
    assert len(lineage["id"]) == 16


def test_replace_column_and_delta_timestamp_windows(lerobot_ds, tmp_path):
    src = td.open(lerobot_ds)
    v1 = td.with_columns(src, {"progress": np.zeros(100, np.float32)}, tmp_path / "v1", stage="a")
    new = np.arange(100, dtype=np.float32) / 100
    v2 = td.with_columns(v1, {"progress": new}, tmp_path / "v2", stage="b")
    np.testing.assert_array_equal(v2.column("progress"), new)
    assert v2.lineage["parents"][0]["id"] == v1.lineage["id"]
    fps = 10
    lr = load_lerobot(v2.root, delta_timestamps={
        "observation.tactile": [-i / fps for i in range(7, -1, -1)],
        "action": [i / fps for i in range(30)],
        "progress": [0.0, 1 / fps]})
    item = lr[45]  # episode 2, frame 5
    assert item["observation.tactile"].shape == (8, 12)
    assert item["action"].shape == (30, 7)
    assert item["observation.tactile_is_pad"].tolist() == [True, True] + [False] * 6
    assert item["progress"].tolist() == pytest.approx([0.45, 0.46])


def test_with_columns_refuses_bad_columns(lerobot_ds, tmp_path):
    src = td.open(lerobot_ds)
    with pytest.raises(TacoError, match="has 3 values"):
        td.with_columns(src, {"progress": np.zeros(3, np.float32)}, tmp_path / "x", stage="t")
    with pytest.raises(TacoError, match="cannot be replaced"):
        td.with_columns(src, {"index": np.zeros(100, np.int64)}, tmp_path / "x", stage="t")
    with pytest.raises(TacoError, match="float64"):
        td.with_columns(src, {"p": np.zeros(100)}, tmp_path / "x", stage="t")
    with pytest.raises(TacoError, match="already exists"):
        td.with_columns(src, {"p": np.zeros(100, np.float32)}, lerobot_ds, stage="t")
    assert not (tmp_path / "x").exists()


def test_failure_midway_leaves_no_output(lerobot_ds, tmp_path, monkeypatch):
    from tacodata.dataset import episode_meta

    before = tree_digest(lerobot_ds)
    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("injected")

    monkeypatch.setattr(episode_meta, "write_episodes_meta", boom)
    monkeypatch.setattr(episode_meta.pq, "write_table", boom)
    src = td.open(lerobot_ds)
    with pytest.raises(RuntimeError, match="injected"):
        td.with_columns(src, {"p": np.zeros(100, np.float32)}, tmp_path / "out", stage="t")
    with pytest.raises(RuntimeError, match="injected"):
        td.select_episodes(src, [0, 1], tmp_path / "out2", stage="t")
    assert calls
    assert list(tmp_path.iterdir()) == []  # neither the output nor a staging directory remains
    assert tree_digest(lerobot_ds) == before


# ---- append_episodes ------------------------------------------------------------------------------
def test_append_episodes_to_lerobot_dataset(lerobot_ds, tmp_path):
    before = tree_digest(lerobot_ds)
    src = td.open(lerobot_ds)
    rng = np.random.default_rng(3)
    eps = [_smooth_episode(rng, 15, 32, source="imagined", parent_episode=2, anchor_frame=5, seed=7)
           for _ in range(2)]
    out = td.append_episodes(src, eps, tmp_path / "app", stage="imagine")
    assert tree_digest(lerobot_ds) == before
    assert out.num_episodes == 7 and out.num_frames == 130
    assert out.tasks == src.tasks + ["new task"]

    # exact video offsets in a new file; old file linked
    meta = _episode_meta(out.root)
    assert [m["episode_index"] for m in meta] == [5, 6]
    assert [m["videos/observation.images.front/file_index"] for m in meta] == [1, 1]
    assert [(m["videos/observation.images.front/from_timestamp"],
             m["videos/observation.images.front/to_timestamp"]) for m in meta] == [(0.0, 1.5), (1.5, 3.0)]
    assert [m["data/file_index"] for m in meta] == [1, 1]
    old = "videos/observation.images.front/chunk-000/file-000.mp4"
    assert _inode(out.root / old) == _inode(lerobot_ds / old)

    lr = load_lerobot(out.root)
    assert len(lr) == 130
    for ep, e in zip((5, 6), eps, strict=True):
        start = ep and out.episode_slice(ep).start
        for t in (0, 7, 14):
            item = lr[start + t]
            np.testing.assert_array_equal(item["observation.tactile"].numpy(), e.columns["observation.tactile"][t])
            img = item["observation.images.front"].numpy().transpose(1, 2, 0) * 255
            assert np.abs(img - e.columns[synthetic.CAMERA][t]).mean() < 6  # lossy AV1, smooth frames
            assert item["task"] == "new task"
    decoded = out.frames(6)
    assert decoded.shape == (15, 32, 32, 3)

    side = out.episodes_sidecar.to_pylist()
    assert side[6]["source"] == "imagined" and side[6]["parent_episode"] == 2 and side[6]["seed"] == 7
    assert side[0]["source"] == "demo" and side[0]["parent_episode"] is None

    # global stats exact over all 130 frames
    allt = out.column("observation.tactile").astype(np.float64)
    st = _stats(out.root)["observation.tactile"]
    np.testing.assert_allclose(st["mean"], allt.mean(axis=0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st["q90"], np.quantile(allt, 0.9, axis=0), rtol=1e-9, atol=1e-12)
    assert _stats(out.root)["observation.images.front"]["count"] == [130]
    assert json.loads((out.root / "meta/info.json").read_text())["splits"] == {"train": "0:7"}


def test_new_dataset_from_arrays_loads_in_lerobot(tmp_path):
    ds = synthetic.write(tmp_path / "syn", 2, 2, length=12, size=32, seed=1)
    lr = load_lerobot(ds.root)
    assert len(lr) == 48 and lr.meta.total_episodes == 4
    item = lr[13]
    assert int(item["frame_index"]) == 1 and int(item["episode_index"]) == 1
    assert float(item["timestamp"]) == pytest.approx(0.1)
    info = json.loads((ds.root / "meta/info.json").read_text())
    vinfo = info["features"][synthetic.CAMERA]["info"]
    assert vinfo["video.codec"] == "av1" and vinfo["video.g"] == 2 and vinfo["video.crf"] == 30
    assert ds.robot == synthetic.ROBOT_JSON
    assert ds.lineage["parents"] == []


def test_append_rejects_bad_episodes_and_writes_nothing(lerobot_ds, tmp_path):
    src = td.open(lerobot_ds)
    rng = np.random.default_rng(0)
    good = _smooth_episode(rng, 10, 32)
    cases = {
        "missing": {k: v for k, v in good.columns.items() if k != "action"},
        "shape": {**good.columns, "observation.tactile": good.columns["observation.tactile"][:, :6]},
        "dtype": {**good.columns, "action": good.columns["action"].astype(np.float64)},
        "nan": {**good.columns, "action": np.where(np.arange(10)[:, None] == 4, np.nan,
                                                   good.columns["action"]).astype(np.float32)},
        "image": {**good.columns, synthetic.CAMERA: good.columns[synthetic.CAMERA][:, :16]},
    }
    messages = {"missing": "missing", "shape": "shape", "dtype": "float32", "nan": "non-finite value at frame 4",
                "image": "uint8"}
    for name, cols in cases.items():
        with pytest.raises(TacoError, match=messages[name]):
            td.append_episodes(src, [td.Episode(cols, "t")], tmp_path / name, stage="t")
        assert not (tmp_path / name).exists()


# ---- select_episodes -------------------------------------------------------------------------------
def test_select_links_whole_files_and_reencodes_mixed(lerobot_ds, tmp_path):
    src = td.open(lerobot_ds)
    rng = np.random.default_rng(5)
    eps = [_smooth_episode(rng, 12, 32, task=f"t{i}") for i in range(3)]
    big = td.append_episodes(src, eps, tmp_path / "big", stage="t")  # file-000: eps 0-4, file-001: eps 5-7
    before = tree_digest(big.root)
    sub = td.select_episodes(big, [0, 1, 2, 3, 4, 6], tmp_path / "sub", stage="filter")
    assert tree_digest(big.root) == before
    assert sub.num_episodes == 6 and sub.num_frames == 112
    whole = "videos/observation.images.front/chunk-000/file-000.mp4"
    assert _inode(sub.root / whole) == _inode(big.root / whole)
    assert not (sub.root / "videos/observation.images.front/chunk-000/file-001.mp4").exists()
    meta = pq.read_table(sub.root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert meta[5]["videos/observation.images.front/file_index"] == 2  # re-encoded into a new file
    assert (meta[5]["videos/observation.images.front/from_timestamp"],
            meta[5]["videos/observation.images.front/to_timestamp"]) == (0.0, 1.2)
    assert sub.tasks == src.tasks + ["t1"]  # unused tasks dropped, order kept

    lr = load_lerobot(sub.root)
    assert len(lr) == 112
    last = lr[111]
    assert int(last["episode_index"]) == 5 and int(last["index"]) == 111 and last["task"] == "t1"
    np.testing.assert_array_equal(last["observation.tactile"].numpy(), eps[1].columns["observation.tactile"][-1])
    np.testing.assert_array_equal(sub.column("observation.tactile")[:100], src.column("observation.tactile"))
    frames = sub.frames(5)
    assert np.abs(frames.astype(float) - eps[1].columns[synthetic.CAMERA]).mean() < 8
    side = sub.episodes_sidecar
    assert side["episode_index"].to_pylist() == list(range(6))
    st = _stats(sub.root)["episode_index"]
    assert st["max"] == [5.0] and st["count"] == [112]


def test_lerobot_tools_accept_our_outputs(lerobot_ds, tmp_path):
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.dataset_tools import delete_episodes

    src = td.open(lerobot_ds)
    rng = np.random.default_rng(9)
    app = td.append_episodes(src, [_smooth_episode(rng, 10, 32)], tmp_path / "app", stage="t")
    sub = td.select_episodes(app, [1, 2, 5], tmp_path / "sub", stage="t")
    deleted = delete_episodes(load_lerobot(app.root), [0], output_dir=tmp_path / "deleted", repo_id="x/del")
    assert deleted.meta.total_episodes == 5 and len(deleted) == 90
    aggregate_datasets(["x/a", "x/b"], "x/agg", roots=[app.root, sub.root], aggr_root=tmp_path / "agg")
    agg = load_lerobot(tmp_path / "agg")
    assert agg.meta.total_episodes == 9 and len(agg) == app.num_frames + sub.num_frames
    item = agg[len(agg) - 1]
    np.testing.assert_array_equal(item["observation.tactile"].numpy(), sub.column("observation.tactile")[-1])
    assert td.open(tmp_path / "agg").check().num_episodes == 9


def test_select_refuses_bad_requests(lerobot_ds, tmp_path):
    src = td.open(lerobot_ds)
    with pytest.raises(TacoError, match="no episode 7"):
        td.select_episodes(src, [0, 7], tmp_path / "x", stage="t")
    with pytest.raises(TacoError, match="no episodes selected"):
        td.select_episodes(src, [], tmp_path / "x", stage="t")
    assert not (tmp_path / "x").exists()


def test_lineage_chain_and_log(lerobot_ds, tmp_path):
    from tacodata.dataset.lineage import chain, content_id

    src = td.open(lerobot_ds)
    a = td.with_columns(src, {"p": np.zeros(100, np.float32)}, tmp_path / "a", stage="annotate")
    b = td.select_episodes(a, [0, 2], tmp_path / "b", stage="filter")
    links = chain(b.root)
    assert [r["stage"] if r else None for _, r in links] == ["filter", "annotate", None]
    assert links[-1][0] == lerobot_ds.resolve()
    assert b.lineage["id"] == content_id(b.root)
    assert a.lineage["parents"][0]["id"] == content_id(lerobot_ds)
    assert layout.read_json(b.root / "meta/tacodata/lineage.json")["parents"][0]["id"] == a.lineage["id"]


def test_select_reencode_respects_video_file_size(lerobot_ds, tmp_path):
    """Re-encoded episodes start a new mp4 once the current one holds video_files_size_in_mb."""
    import shutil

    shutil.copytree(lerobot_ds, tmp_path / "small")
    info = layout.read_json(tmp_path / "small" / layout.INFO)
    cam = "observation.images.front"
    whole = td.select_episodes(td.open(lerobot_ds), [0, 2, 4], tmp_path / "whole", stage="t")
    assert len({whole.video_file(cam, i)[0] for i in range(3)}) == 1  # the declared size fits all three
    info["video_files_size_in_mb"] = 1e-6  # a byte: a new file as soon as the encoder has written any
    layout.write_json(tmp_path / "small" / layout.INFO, info)
    sub = td.select_episodes(td.open(tmp_path / "small"), [0, 2, 4], tmp_path / "sub", stage="t")
    files = [sub.video_file(cam, i)[0] for i in range(3)]
    assert len(set(files)) >= 2 and all(f.is_file() for f in files)
    lr = load_lerobot(sub.root)  # lerobot finds each episode in its own file
    assert len(lr) == 60 and int(lr[59]["episode_index"]) == 2
    for i, ep in enumerate((0, 2, 4)):
        start, stop = sub.video_file(cam, i)[1:]
        assert stop - start == pytest.approx(2.0)
        assert np.abs(sub.frames(i).astype(float) - td.open(lerobot_ds).frames(ep)).mean() < 8


def test_staged_file_and_atomic_write(tmp_path):
    from tacodata.dataset.staging import STAGING_MARK
    from tacodata.errors import OutputExists

    target = tmp_path / "bounds.json"
    td.atomic_write_json(target, {"a": 1})
    assert layout.read_json(target) == {"a": 1}
    td.atomic_write_text(target, "replaced\n")
    assert target.read_text() == "replaced\n"
    with pytest.raises(OutputExists):
        td.atomic_write_text(target, "x", overwrite=False)
    with pytest.raises(RuntimeError), td.staged_file(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "replaced\n"  # the old file, whole
    with pytest.raises(RuntimeError), td.staged_dir(tmp_path / "ckpt") as tmp:
        (tmp / "weights").write_text("half")
        raise RuntimeError("interrupted")
    assert not (tmp_path / "ckpt").exists()
    with td.staged_dir(tmp_path / "ckpt") as tmp:
        (tmp / "weights").write_text("whole")
    assert (tmp_path / "ckpt" / "weights").read_text() == "whole"
    with pytest.raises(OutputExists), td.staged_dir(tmp_path / "ckpt"):
        pass
    # staged_path: a trainer that makes its own output directory (or file) at a fresh path
    with pytest.raises(RuntimeError), td.staged_path(tmp_path / "model") as tmp:
        assert not tmp.exists()
        tmp.mkdir()
        (tmp / "weights").write_text("half")
        raise RuntimeError("interrupted")
    assert not (tmp_path / "model").exists()
    with td.staged_path(tmp_path / "model") as tmp:
        tmp.mkdir()
        (tmp / "weights").write_text("whole")
    assert (tmp_path / "model" / "weights").read_text() == "whole"
    with pytest.raises(OutputExists), td.staged_path(tmp_path / "model"):
        pass
    assert not [p for p in tmp_path.iterdir() if STAGING_MARK in p.name]


def test_select_with_columns_is_one_version(lerobot_ds, tmp_path):
    src = td.open(lerobot_ds)
    kept = [1, 3]
    n = int(src.lengths[kept].sum())
    state = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    tactile = -src.column("observation.tactile")[np.concatenate([np.arange(20, 40), np.arange(60, 80)])]
    sub = td.select_episodes(src, kept, tmp_path / "sub", stage="filter",
                             columns={"observation.derived": state, "observation.tactile": tactile},
                             names={"observation.derived": ["a", "b"]})
    assert sub.lineage["parents"][0]["path"] == str(lerobot_ds.resolve())  # the source itself, no intermediate
    np.testing.assert_array_equal(sub.column("observation.derived"), state)
    np.testing.assert_array_equal(sub.column("observation.tactile"), tactile)
    assert sub.features["observation.derived"]["names"] == ["a", "b"]
    st = _stats(sub.root)["observation.derived"]
    assert st["max"] == [float(state[:, 0].max()), float(state[:, 1].max())] and st["count"] == [n]
    lr = load_lerobot(sub.root)
    np.testing.assert_array_equal(lr[n - 1]["observation.derived"].numpy(), state[-1])
    with pytest.raises(TacoError, match="in the kept episodes"):
        td.select_episodes(src, kept, tmp_path / "bad", stage="t", columns={"x": np.zeros(100, np.float32)})
    assert not (tmp_path / "bad").exists()

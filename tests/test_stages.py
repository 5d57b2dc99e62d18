"""annotate → progress (oracle) → anchor → label through the CLI, on datasets lerobot wrote."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tacodata.dataset as td
from tacodata import synthetic
from tacodata.stages.anchor import candidate_set

from .conftest import assert_user_error, load_lerobot, tree_digest
from .conftest import cli as run


def keyframe_doc(ds):
    side = ds.episodes_sidecar.to_pylist()
    return {"subtasks": 2, "episodes": [
        {"episode_index": r["episode_index"], "outcome": r["outcome"], "keyframes": r["keyframes"],
         **({"failure_onset": r["failure_onset"]} if r["outcome"] == "failure" else {})} for r in side]}


@pytest.fixture(scope="module")
def chain(tmp_path_factory, lerobot_ds):
    """The stage chain run once through the CLI: {name: path}."""
    base = tmp_path_factory.mktemp("chain")
    kf = base / "kf.json"
    kf.write_text(json.dumps(keyframe_doc(td.open(lerobot_ds))))
    steps = {"annotated": ("annotate", lerobot_ds, "--keyframes", kf),
             "progress": ("progress", base / "annotated", "--model", "oracle"),
             "anchored": ("anchor", base / "progress", "--window", "3", "--eps", "0.01", "--max-anchors", "4"),
             "labelled": ("label", base / "anchored")}
    paths = {"source": lerobot_ds, "kf": kf}
    for name, (cmd, *args) in steps.items():
        res = run(cmd, *args, "-o", base / name)
        assert res.returncode == 0, res.stderr
        paths[name] = base / name
    return paths


def test_annotate_writes_signed_progress(chain):
    ds = td.open(chain["annotated"])
    side = ds.episodes_sidecar.to_pylist()
    p = ds.column("progress")
    for r in side:
        seg = p[ds.episode_slice(r["episode_index"])]
        k = r["keyframes"]
        assert seg[k[0]] == pytest.approx(0.5) and seg[0] == 0
        if r["outcome"] == "success":
            assert seg[-1] == pytest.approx(1.0)
        else:
            onset = r["failure_onset"]
            assert (seg[onset:] <= 0).all() and (seg[:onset] >= 0).all()
        assert r["keyframe_values"][0] == pytest.approx(0.5)
    lr = load_lerobot(ds.root, delta_timestamps={"observation.tactile": [-i / 10 for i in range(7, -1, -1)],
                                                 "action": [i / 10 for i in range(30)],
                                                 "progress": [-0.1, 0.0]})
    item = lr[25]
    assert item["observation.tactile"].shape == (8, 12) and item["action"].shape == (30, 7)
    assert item["progress"].tolist() == pytest.approx(p[24:26].tolist())
    assert td.open(chain["source"]).sidecar("episodes")["keyframes"].to_pylist() == [
        r["keyframes"] for r in side]


def test_annotate_from_sidecar_matches_file(chain, tmp_path):
    res = run("annotate", chain["source"], "-o", tmp_path / "a")
    assert res.returncode == 0, res.stderr
    np.testing.assert_array_equal(td.open(tmp_path / "a").column("progress"),
                                  td.open(chain["annotated"]).column("progress"))


def test_oracle_copies_progress(chain):
    ds = td.open(chain["progress"])
    np.testing.assert_array_equal(ds.column("progress_pred"), ds.column("progress"))
    assert ds.lineage["params"] == {"model": "oracle"}


def test_anchors_are_a_subset_of_the_candidate_set(chain):
    ds = td.open(chain["anchored"])
    anchors = ds.sidecar("anchors").to_pylist()
    side = ds.episodes_sidecar.to_pylist()
    failed = [r["episode_index"] for r in side if r["source"] == "rollout" and r["outcome"] == "failure"]
    assert failed and {a["episode_index"] for a in anchors} <= set(failed)
    for e in failed:
        p = ds.column("progress_pred")[ds.episode_slice(e)]
        a = candidate_set(p, 3, 0.01)
        mine = sorted(x["frame_index"] for x in anchors if x["episode_index"] == e)
        assert set(mine) <= set(a.tolist()) and len(mine) <= 4
        assert side[e]["estimated_onset"] == (int(a[0]) if len(a) else -1)
        assert mine[0] == a[0]
        assert all(x["window"] == 3 and x["eps"] == 0.01 for x in anchors)
    assert all(r["estimated_onset"] == -1 for r in side if r["episode_index"] not in failed)


def test_label_follows_the_rules(chain):
    ds = td.open(chain["labelled"])
    y = ds.column("advantage")
    assert y.dtype == np.int64
    for r in ds.episodes_sidecar.to_pylist():
        seg = y[ds.episode_slice(r["episode_index"])]
        if r["outcome"] == "success":
            assert (seg == 1).all()
        else:
            t = r["estimated_onset"]
            assert (seg[:t] == 1).all() and (seg[t:] == 0).all()
    lr = load_lerobot(ds.root, delta_timestamps={"advantage": [0.0, 0.1]})
    assert lr[0]["advantage"].tolist() == [1, 1]
    res = run("log", ds.root)
    assert [s in res.stdout for s in ("label", "anchor", "progress", "annotate")] == [True] * 4


def test_label_before_onset_0_labels_the_whole_failed_rollout_negative(chain, tmp_path):
    res = run("label", chain["anchored"], "--before-onset", "0", "-o", tmp_path / "neg")
    assert res.returncode == 0, res.stderr
    ds, paper = td.open(tmp_path / "neg"), td.open(chain["labelled"])
    y, y_paper = ds.column("advantage"), paper.column("advantage")
    failed = [r for r in ds.episodes_sidecar.to_pylist() if r["outcome"] == "failure"]
    assert failed and any(r["estimated_onset"] > 0 for r in failed)   # the paper's rule has y = 1 frames there
    for r in ds.episodes_sidecar.to_pylist():
        sl = ds.episode_slice(r["episode_index"])
        assert (y[sl] == (1 if r["outcome"] == "success" else 0)).all()
        if r["outcome"] == "success":
            assert (y_paper[sl] == 1).all()
    assert ds.lineage["params"]["before_onset"] == 0 and paper.lineage["params"]["before_onset"] == 1
    before = tree_digest(chain["anchored"])
    bad = run("label", chain["anchored"], "--before-onset", "2", "-o", tmp_path / "bad")
    assert_user_error(bad, "--before-onset must be 0 or 1")
    assert not (tmp_path / "bad").exists() and tree_digest(chain["anchored"]) == before


def _corrections(tmp_path, n=4, length=12):
    """A dataset of imagined candidates with the real dataset's features (as filter would keep)."""
    size = 32
    feats = {**synthetic.features(size), "progress_pred": {"dtype": "float32", "shape": [1], "names": None}}
    eps = []
    for i, (cols, _, _) in enumerate(synthetic.episodes(n, 0, length=length, size=size, seed=11)):
        cols["progress_pred"] = np.linspace(0.4, 0.9, length).astype(np.float32)
        eps.append(td.Episode(cols, "a second task", {"source": "imagined", "parent_episode": 2,
                                                      "anchor_frame": 5, "seed": i, "gain": 0.5}))
    return td.append_episodes(None, eps, tmp_path / "kept", stage="filter", fps=10, features=feats, robot_type="fr3")


def test_label_aggregates_corrections(chain, tmp_path):
    kept = _corrections(tmp_path)
    before = tree_digest(kept.root)
    res = run("label", chain["anchored"], "--corrections", kept.root, "-o", tmp_path / "train")
    assert res.returncode == 0, res.stderr
    assert tree_digest(kept.root) == before
    train = td.open(tmp_path / "train")
    src = td.open(chain["anchored"])
    assert train.num_episodes == src.num_episodes + 4
    sources = train.episodes_sidecar["source"].to_pylist()
    assert sources[-4:] == ["imagined"] * 4 and sources[:5] == src.episodes_sidecar["source"].to_pylist()
    y = train.column("advantage")
    assert (y[src.num_frames:] == 1).all()
    np.testing.assert_array_equal(y[:src.num_frames], td.open(chain["labelled"]).column("advantage"))
    assert "progress" not in train.features and "progress_pred" in train.features
    assert train.lineage["params"]["dropped_columns"] == ["progress"]
    lr = load_lerobot(train.root, delta_timestamps={"observation.tactile": [-i / 10 for i in range(7, -1, -1)]})
    last = lr[len(lr) - 1]
    assert int(last["advantage"]) == 1 and last["task"] == "a second task"
    np.testing.assert_array_equal(last["observation.tactile"][-1].numpy(), kept.column("observation.tactile")[-1])
    frames = train.frames(train.num_episodes - 1)
    assert np.abs(frames.astype(float) - kept.frames(3)).max() == 0  # same bytes, hard-linked video


def test_label_ratio_caps_imagined_frames(chain, tmp_path):
    kept = _corrections(tmp_path, n=6, length=12)
    res = run("label", chain["anchored"], "--corrections", kept.root, "--ratio", "1:0.3", "--seed", "4",
              "-o", tmp_path / "train")
    assert res.returncode == 0, res.stderr
    train = td.open(tmp_path / "train")
    imagined = sum(n for n, s in zip(train.lengths, train.episodes_sidecar["source"].to_pylist(), strict=True)
                   if s == "imagined")
    assert imagined <= 0.3 * 100 and imagined == 24  # two of six 12-frame corrections fit 30 frames
    res2 = run("label", chain["anchored"], "--corrections", kept.root, "--ratio", "1:0.3", "--seed", "4",
               "-o", tmp_path / "train2")
    assert res2.returncode == 0
    seeds = [td.open(p).episodes_sidecar["seed"].to_pylist()[-2:] for p in (tmp_path / "train", tmp_path / "train2")]
    assert seeds[0] == seeds[1]
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temporary subset left


# ---- bad input (CONTRACT §5) ------------------------------------------------------------------------
@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["episodes"].pop(), "episode 4 has no annotation"),
    (lambda d: d["episodes"].append({**d["episodes"][0], "episode_index": 9}), "episode 9 is not in"),
    (lambda d: d["episodes"].append(dict(d["episodes"][0])), "episode 0 appears twice"),
    (lambda d: d["episodes"][1].update(outcome="maybe"), "episodes/1/outcome"),
    (lambda d: d["episodes"][1].update(keyframes=[12, 5]), "episode 1: keyframes must be strictly increasing"),
    (lambda d: d["episodes"][1].update(keyframes=[5, 20]), "episode 1: keyframe 20 is outside"),
    (lambda d: d["episodes"][0].update(keyframes=[5]), "episode 0: a success must reach progress 1"),
    (lambda d: d.update(subtasks=0), "subtasks"),
    (lambda d: d["episodes"][0].update(keyframes=[[5, 1.5], 9]), "episodes/0/keyframes/0"),
])
def test_bad_keyframe_files(chain, tmp_path, edit, message):
    doc = json.loads(chain["kf"].read_text())
    edit(doc)
    kf = tmp_path / "kf.json"
    kf.write_text(json.dumps(doc))
    assert_user_error(run("annotate", chain["source"], "--keyframes", kf, "-o", tmp_path / "out"), message)
    assert not (tmp_path / "out").exists()


def test_bad_stage_inputs(chain, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{oops")
    assert_user_error(run("annotate", chain["source"], "--keyframes", bad, "-o", tmp_path / "o"), "not valid JSON")
    assert_user_error(run("annotate", chain["source"], "--keyframes", tmp_path / "none.json", "-o", tmp_path / "o"),
                      "file not found")
    assert_user_error(run("progress", chain["annotated"], "--model", "nope", "-o", tmp_path / "o"),
                      "unknown backend 'nope'", "oracle")
    assert_user_error(run("progress", chain["source"], "--model", "oracle", "-o", tmp_path / "o"),
                      "run `tacodata annotate` first")
    assert_user_error(run("anchor", chain["annotated"], "-o", tmp_path / "o"), "no column 'progress_pred'")
    assert_user_error(run("anchor", chain["progress"], "--window", "0", "-o", tmp_path / "o"), "--window")
    assert_user_error(run("label", chain["progress"], "-o", tmp_path / "o"), "run `tacodata anchor` first")
    assert_user_error(run("label", chain["source"], "-o", tmp_path / "o"), "no anchors")
    assert_user_error(run("label", chain["anchored"], "--ratio", "1:2", "-o", tmp_path / "o"), "--corrections")
    assert_user_error(run("label", chain["anchored"], "--corrections", chain["source"], "-o", tmp_path / "o"),
                      "must be imagined")
    assert_user_error(run("annotate", chain["source"], "-o", chain["annotated"]), "already exists")
    assert not (tmp_path / "o").exists()


def test_corrections_missing_a_feature(chain, tmp_path):
    size = 32
    feats = {k: v for k, v in synthetic.features(size).items() if k != "observation.state"}
    cols, _, _ = next(synthetic.episodes(1, 0, length=10, size=size, seed=3))
    cols.pop("observation.state")
    kept = td.append_episodes(None, [td.Episode(cols, "t", {"source": "imagined"})], tmp_path / "k", stage="t",
                              fps=10, features=feats)
    assert_user_error(run("label", chain["anchored"], "--corrections", kept.root, "-o", tmp_path / "o"),
                      "lack feature(s) observation.state")

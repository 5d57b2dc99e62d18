"""Every stage's version carries its stats (tacodata.stats): counts and typed drop reasons that
are right on a small dataset, kept in lineage.json, printed by the CLI; and a new stage fits the
contract with one module and one registration (the worked example of docs/architecture.md)."""

from __future__ import annotations

import numpy as np
import pytest

import tacodata.dataset as td
from tacodata.stages.anchor import anchor
from tacodata.stages.annotate import annotate
from tacodata.stages.edit import merge, select, split
from tacodata.stages.label import label
from tacodata.stages.progress import progress
from tacodata.stats import Skip, StageStats, Stats, line

from .conftest import cli as run

WINDOW, MAX_ANCHORS = 3, 4


@pytest.fixture(scope="module")
def annotated(tmp_path_factory, lerobot_ds):
    return annotate(td.open(lerobot_ds), out=tmp_path_factory.mktemp("stats") / "annotated", subtasks=2)


def _with_progress(ann, out, stalled: set[int]):
    """progress_pred rising on every episode, flat (a stall everywhere) on the ``stalled`` ones."""
    cols = np.concatenate([np.zeros(n, np.float32) if e in stalled else np.linspace(0, 1, n, dtype=np.float32)
                           for e, n in enumerate(ann.lengths)])
    return td.with_columns(ann, {"progress_pred": cols}, out, stage="test-progress")


def test_annotate_counts_outcomes(annotated):
    side = annotated.episodes_sidecar.to_pylist()
    s = annotated.stats
    assert isinstance(s, StageStats)
    assert s.counts == {"episodes": len(side), "successes": sum(r["outcome"] == "success" for r in side),
                        "failures": sum(r["outcome"] == "failure" for r in side), "frames": annotated.num_frames}
    assert s.counts["failures"] >= 2 and not s.dropped


def test_progress_counts_frames(annotated, tmp_path):
    from tacodata.backends import ProgressModel, resolve

    res = progress(annotated, resolve("oracle", ProgressModel), out=tmp_path / "p", spec="oracle")
    assert res.stats.counts == {"episodes": annotated.num_episodes, "frames": annotated.num_frames}


def test_anchor_counts_anchors_and_skips(annotated, tmp_path):
    side = annotated.episodes_sidecar.to_pylist()
    failed = [r["episode_index"] for r in side if r["source"] == "rollout" and r["outcome"] == "failure"]
    stalled = {failed[0]}
    res = anchor(_with_progress(annotated, tmp_path / "p", stalled), out=tmp_path / "a", window=WINDOW, eps=0.01,
                 max_anchors=MAX_ANCHORS)
    n_stalled = min(MAX_ANCHORS, int(annotated.lengths[failed[0]]) - WINDOW)
    assert res.sidecar("anchors").num_rows == n_stalled
    assert res.stats.counts == {"anchors": n_stalled, "failed rollouts with anchors": 1}
    assert res.stats.dropped == {Skip.DEMO: sum(r["source"] == "demo" for r in side),
                                 Skip.SUCCESSFUL: sum(r["source"] == "rollout" and r["outcome"] == "success"
                                                      for r in side),
                                 Skip.NO_STALL: len(failed) - 1}
    assert all(isinstance(k, Skip) for k in res.stats.dropped)  # typed, read back from lineage.json
    assert td.open(res.root).stats == res.stats
    text = line("anchor", res.stats)
    assert text.startswith(f"anchor: {n_stalled} anchors, 1 failed rollouts with anchors; skipped: ")
    assert f"{len(failed) - 1} no stall" in text


def test_label_counts_labels_and_the_ratio_cap(annotated, tmp_path):
    from .test_stages import _corrections

    lab = label(annotated, out=tmp_path / "l", onsets="annotated")
    y = lab.column("advantage")
    assert lab.stats.counts == {"episodes": annotated.num_episodes, "frames": annotated.num_frames,
                                "frames with y=1": int(y.sum())}
    assert 0 < lab.stats.counts["frames with y=1"] < annotated.num_frames
    kept = _corrections(tmp_path, n=6, length=12)
    anc = anchor(_with_progress(annotated, tmp_path / "p", set()), out=tmp_path / "a", window=WINDOW, eps=0.01)
    train = label(anc, out=tmp_path / "t", corrections=kept, ratio=0.3, seed=4)
    imagined = train.num_episodes - anc.num_episodes
    assert 0 < imagined < 6
    assert train.stats.counts["corrections"] == imagined
    assert train.stats.dropped == {Skip.OVER_RATIO: 6 - imagined}
    assert train.stats.counts["frames"] == train.num_frames
    assert train.stats.counts["frames with y=1"] == int(train.column("advantage").sum())


def test_edit_stats(annotated, tmp_path):
    n = annotated.num_episodes
    sub = select(annotated, [0, 2], out=tmp_path / "s")
    assert sub.stats.counts == {"episodes": 2} and sub.stats.dropped == {Skip.NOT_SELECTED: n - 2}
    train, val = split(annotated, out=tmp_path / "parts", val=0.4, seed=0)
    assert train.stats.counts["episodes"] + val.stats.counts["episodes"] == n
    assert train.stats.dropped == {Skip.OTHER_PART: val.num_episodes}
    both = merge([train, val], out=tmp_path / "m")
    assert both.stats.counts == {"inputs": 2, "episodes": n, "frames": annotated.num_frames,
                                 "columns not carried": 0}


def test_the_cli_prints_the_stats_line(annotated, tmp_path):
    res = run("select", annotated.root, "--episodes", "0,1", "-o", tmp_path / "s")
    assert res.returncode == 0, res.stderr
    assert f"select: 2 episodes; skipped: {annotated.num_episodes - 2} not selected" in res.stdout
    log = run("log", tmp_path / "s")  # every version in the chain with what its stage did
    assert f"2 episodes; skipped: {annotated.num_episodes - 2} not selected" in log.stdout
    assert f"{annotated.num_episodes} episodes, {annotated.stats.counts['successes']} successes" in log.stdout


def test_stats_round_trip_and_filter_conforms():
    s = Stats({"anchors": 3}, {Skip.NO_STALL: 2, Skip.DEMO: 0})
    assert s.as_dict() == {"counts": {"anchors": 3}, "dropped": {"no stall": 2}}
    assert Stats.from_dict(s.as_dict()).dropped == {Skip.NO_STALL: 2}
    assert s.text() == "3 anchors; skipped: 2 no stall"
    from tacodata.stages.filter import Code, FilterStats

    fs = FilterStats(4, 3, 2, {Code.TACTILE: 1, Code.RANKED_OUT: 1})
    assert isinstance(fs, StageStats)  # the filter's stats are the same protocol, printed alike
    assert line("filter", fs) == "filter: 4 candidates, 3 valid, 2 kept; skipped: 1 tactile, 1 ranked out"


def test_every_stage_runs_to_version_and_stats(annotated, tmp_path):
    """Stage.run gives (version, stats) for each stage alike."""
    from tacodata.stages import STAGES

    version, stats = STAGES["label"].run(annotated, out=tmp_path / "l", onsets="annotated")
    assert isinstance(stats, StageStats) and stats == td.open(version.root).stats


# ---- the worked example: a new stage is one module and one registration ------------------------------
def smooth(src, *, out, window: int = 5):
    """Savitzky-Golay smoothing of the tactile channels, per episode (a new version)."""
    from scipy.signal import savgol_filter

    x = src.column("observation.tactile")
    y = np.empty_like(x)
    for e in range(src.num_episodes):
        sl = src.episode_slice(e)
        y[sl] = savgol_filter(x[sl], min(window, sl.stop - sl.start) | 1, 2, axis=0)
    return td.with_columns(src, {"observation.tactile": y}, out, stage="smooth", params={"window": window},
                           stage_stats=Stats({"episodes": src.num_episodes, "frames": src.num_frames}))


def test_a_new_stage_fits(annotated, tmp_path, monkeypatch):
    import tacodata.stages as stages
    from tacodata.errors import MissingColumn

    entry = stages.Stage("smooth", f"{__name__}:smooth", requires=("observation.tactile",),
                         adds=("observation.tactile",), params={"window": "window"})
    monkeypatch.setitem(stages.STAGES, "smooth", entry)
    assert stages.defaults()["smooth"] == {"window": 5}  # the default lives in the signature only
    entry.check_input(annotated)
    bare = td.select_episodes(annotated, [0], tmp_path / "one", stage="test")
    no_tactile = td.concatenate([(bare, {})], tmp_path / "bare", stage="test",
                                keep=[k for k in bare.features if k != "observation.tactile"
                                      and bare.features[k]["dtype"] != "video"
                                      and k not in ("timestamp", "frame_index", "episode_index", "index",
                                                    "task_index")])
    with pytest.raises(MissingColumn, match="smooth needs observation.tactile"):
        entry.check_input(no_tactile)
    res, stats = entry.run(annotated, out=tmp_path / "smoothed", **stages.defaults()["smooth"])
    assert stats == res.stats
    assert res.stats.counts == {"episodes": annotated.num_episodes, "frames": annotated.num_frames}
    assert res.lineage["parents"][0]["id"] == annotated.lineage["id"]
    x, y = annotated.column("observation.tactile"), res.column("observation.tactile")
    assert x.shape == y.shape and not np.array_equal(x, y)
    assert np.abs(np.diff(y, 2, axis=0)).mean() < np.abs(np.diff(x, 2, axis=0)).mean()  # smoother

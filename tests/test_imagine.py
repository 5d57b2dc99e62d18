"""imagine with the sim generator and a (tiny, freshly trained) IDVM labeller; resume after a kill."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import tacodata.dataset as td

from .conftest import assert_user_error, load_lerobot, tree_digest
from .conftest import cli as run

K1, H = 2, 5


@pytest.fixture(scope="module")
def anchored(tmp_path_factory):
    """A small simulated wipe dataset, annotated, IDVM-labelled and anchored (2 anchors per failure)."""
    from tacodata.backends import resolve
    from tacodata.models.train import TrainOptions, train
    from tacodata.sim import generate
    from tacodata.stages.anchor import anchor
    from tacodata.stages.annotate import annotate
    from tacodata.stages.progress import progress

    base = tmp_path_factory.mktemp("imagine")
    src = generate("wipe_whiteboard", base / "sim", demos=1, rollouts=3, seed=3, size=32, length=30,
                   progress=False, workers=1)
    ann = annotate(src, out=base / "annotated", subtasks=2)
    train(ann, base / "idvm", TrainOptions(steps=20, batch_size=16, image_size=32, val_fraction=0.0))
    spec = f"idvm:{base / 'idvm'}"
    prog = progress(ann, resolve(spec), out=base / "progress", spec=spec)
    # a permissive threshold so every rollout has anchors, whatever the tiny model predicts
    anc = anchor(prog, out=base / "anchored", window=2, eps=10.0, max_anchors=2)
    side = anc.episodes_sidecar.to_pylist()
    assert any(r["source"] == "rollout" and r["outcome"] == "failure" for r in side), "seed 3 gave no failed rollout"
    return {"anchored": anc, "model": spec, "base": base}


def test_imagine_sim_candidates(anchored, tmp_path):
    anc = anchored["anchored"]
    before = tree_digest(anc.root)
    res = run("imagine", anc.root, "--generator", "sim", "--model", anchored["model"], "--k1", K1,
              "--horizon", H, "--seed", 7, "-o", tmp_path / "cands")
    assert res.returncode == 0, res.stderr
    assert tree_digest(anc.root) == before
    cands = td.open(tmp_path / "cands")
    anchors = anc.sidecar("anchors").to_pylist()
    assert cands.num_episodes == K1 * len(anchors) and set(cands.lengths) == {H + 1}
    side = cands.episodes_sidecar.to_pylist()
    assert {r["source"] for r in side} == {"imagined"}
    assert [(r["parent_episode"], r["anchor_frame"]) for r in side] == [
        (a["episode_index"], a["frame_index"]) for a in anchors for _ in range(K1)]
    from tacodata.stages.imagine import candidate_seeds

    a0 = anchors[0]
    assert [r["seed"] for r in side[:K1]] == candidate_seeds(7, a0["episode_index"], a0["frame_index"], K1)
    assert len({r["seed"] for r in side}) == len(side)  # independent seeds
    # frame 0 is the real anchor frame: tactile, state and (decoded) image
    row = anc.episode_slice(a0["episode_index"]).start + a0["frame_index"]
    np.testing.assert_array_equal(cands.column("observation.tactile")[0], anc.column("observation.tactile")[row])
    np.testing.assert_array_equal(cands.column("observation.state")[0], anc.column("observation.state")[row])
    real = anc.frames(a0["episode_index"])[a0["frame_index"]].astype(int)
    assert np.abs(cands.frames(0)[0].astype(int) - real).mean() < 8
    assert side[0]["anchor_progress"] == pytest.approx(float(anc.column("progress_pred")[row]))
    # the IDVM labels every frame; the sim's ground-truth commands are kept beside
    assert cands.features["action"]["shape"] == [7] and cands.features["action.commanded"]["shape"] == [7]
    p = cands.column("progress_pred")
    assert np.isfinite(p).all()
    assert side[0]["gain"] == pytest.approx(float(p[H] - side[0]["anchor_progress"]), abs=1e-5)
    # the candidates move: the commanded actions are not all zero and frames change
    assert np.abs(cands.column("action.commanded")).sum() > 0
    assert cands.lineage["parents"][0]["id"] == anc.lineage["id"]
    assert len(load_lerobot(cands.root)) == cands.num_frames
    assert not (tmp_path / ".cands.work").exists()


def test_imagine_resumes_after_kill(anchored, tmp_path):
    """Kill imagine after its first finished anchor; the rerun finishes with the same result."""
    anc = anchored["anchored"]
    args = [sys.executable, "-m", "tacodata.cli", "imagine", str(anc.root), "--generator", "sim", "--model",
            anchored["model"], "--k1", str(K1), "--horizon", str(H), "-o"]
    full = subprocess.run(args + [str(tmp_path / "full")], capture_output=True, text=True, timeout=600)
    assert full.returncode == 0, full.stderr
    work = tmp_path / ".killed.work"
    proc = subprocess.Popen(args + [str(tmp_path / "killed")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not list(work.glob("*.npz")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    units = list(work.glob("*.npz"))
    assert units, "no unit finished before the deadline"
    assert not (tmp_path / "killed").exists()
    stamp = {u: u.stat().st_mtime_ns for u in units}
    res = subprocess.run(args + [str(tmp_path / "killed")], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    # the finished units were reused, not redone (the work directory is gone afterwards, so the
    # command's own count is the evidence)
    assert f"imagine: reused {len(stamp)} finished anchors" in res.stderr, res.stderr
    a, b = td.open(tmp_path / "full"), td.open(tmp_path / "killed")
    n_anchors = anc.sidecar("anchors").num_rows
    assert b.stats.counts == {"anchors": n_anchors, "candidates": K1 * n_anchors,
                              "anchors reused from an interrupted run": len(stamp)}
    assert a.stats.counts["anchors reused from an interrupted run"] == 0
    assert "imagine: " in res.stdout and f"{len(stamp)} anchors reused" in res.stdout  # the CLI's stats line
    for col in ("observation.tactile", "observation.state", "action", "progress_pred", "action.commanded"):
        np.testing.assert_array_equal(a.column(col), b.column(col))
    assert a.episodes_sidecar.to_pylist() == b.episodes_sidecar.to_pylist()
    np.testing.assert_array_equal(a.frames(1), b.frames(1))


def test_imagine_bad_inputs(anchored, tmp_path):
    anc = anchored["anchored"]
    base = anchored["base"]
    assert_user_error(run("imagine", base / "annotated", "--generator", "sim", "--model", anchored["model"],
                          "-o", tmp_path / "o"), "no anchors")
    assert_user_error(run("imagine", anc.root, "--generator", "nope", "--model", anchored["model"],
                          "-o", tmp_path / "o"), "unknown backend 'nope'")
    assert_user_error(run("imagine", anc.root, "--generator", "sim", "--model", "oracle", "--k1", "1",
                          "--horizon", "2", "-o", tmp_path / "o"), "oracle cannot label")
    assert_user_error(run("imagine", anc.root, "--generator", "sim", "--model", anchored["model"], "--k1", "0",
                          "-o", tmp_path / "o"), "--k1")
    assert not (tmp_path / "o").exists()


def test_imagine_through_tacodata_serve(anchored, tmp_path):
    """`tacodata serve sim` on 127.0.0.1 and `--generator remote:URL` give the local candidates."""
    import json
    import socket
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "tacodata.cli", "serve", "sim", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.time() + 120
        while True:
            try:
                with urllib.request.urlopen(url + "/health", timeout=5) as r:
                    assert json.loads(r.read()) == {"generator": "sim"}
                break
            except OSError:
                assert time.time() < deadline and server.poll() is None, "the server did not start"
                time.sleep(0.2)
        anc = anchored["anchored"]
        for gen, out in (("sim", "local"), (f"remote:{url}", "remote")):
            res = run("imagine", anc.root, "--generator", gen, "--model", anchored["model"], "--k1", K1,
                      "--horizon", H, "-o", tmp_path / out)
            assert res.returncode == 0, res.stderr
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
    a, b = td.open(tmp_path / "local"), td.open(tmp_path / "remote")
    for col in ("observation.tactile", "observation.state", "action", "progress_pred", "action.commanded"):
        np.testing.assert_array_equal(a.column(col), b.column(col))
    np.testing.assert_array_equal(a.frames(1), b.frames(1))
    assert [r["seed"] for r in a.episodes_sidecar.to_pylist()] == [r["seed"] for r in b.episodes_sidecar.to_pylist()]


def test_imagine_gives_the_sim_generator_the_recorded_task(anchored):
    """run_anchor's Anchor carries the task of the dataset's sim.json (``scene``, read by
    ``recorded_task``); a dataset without one (a real recording) carries None."""
    from tacodata.backends import resolve
    from tacodata.backends.sim import SimGenerator
    from tacodata.sim.env import recorded_task
    from tacodata.stages.imagine import run_anchor

    seen = []

    class Recording(SimGenerator):
        def sample(self, anchor, seeds, horizon):
            seen.append(anchor.scene)
            return super().sample(anchor, seeds, horizon)

    anc = anchored["anchored"]
    row = anc.sidecar("anchors").to_pylist()[0]
    out = run_anchor(anc, Recording(), resolve(anchored["model"]), row, k1=1, horizon=2, seed=0,
                     camera="observation.images.front")
    assert seen == ["wipe_whiteboard"] == [recorded_task(anc)] and len(out["frames"]) == 1
    (anc.sidecar_path("sim.json")).rename(anc.root / "sim.json.away")
    try:
        assert recorded_task(anc) is None
    finally:
        (anc.root / "sim.json.away").rename(anc.sidecar_path("sim.json"))


def test_the_probe_re_simulates_with_the_generator_the_segments_were_imagined_with(anchored, tmp_path, capsys):
    """benchmarks/policy_probe.py counts a correction's end by re-simulating it: with the spec in
    the imagine stage's lineage (sim:retry re-times the expert), also for a version filtered from
    the candidates. Before session 28 it always re-ran the plain sim generator."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from policy_probe import _imagined_with

    from tacodata.backends import resolve
    from tacodata.stages.imagine import imagine

    made = {}
    for spec in ("sim:retry", "sim"):
        made[spec] = imagine(anchored["anchored"], resolve(spec), resolve(anchored["model"]), out=tmp_path / spec,
                             k1=1, horizon=3, seed=1, generator_spec=spec, model_spec=anchored["model"])
        assert _imagined_with(made[spec]).retry is (spec == "sim:retry")
    kept = td.select_episodes(made["sim:retry"], [0], tmp_path / "kept", stage="filter")
    assert kept.lineage["stage"] == "filter" and _imagined_with(kept).retry is True
    # a bench loop's own generator is recorded as a description of its spread: rebuilt from it
    for i, (text, want) in enumerate((("sim (retry, offset std 0.001 m, noise std 0.0 m)", (True, [0.001], 0.0)),
                       ("sim (offset std 0.001 m, noise std 0.0 m)", (False, [0.001], 0.0)),
                       ("sim (offset std (0.006, 0.006, 0.0015) m)", (False, [0.006, 0.006, 0.0015], 0.0015)))):
        described = td.select_episodes(made["sim"], [0], tmp_path / f"described{i}", stage="imagine",
                                       params={"generator": text})
        gen = _imagined_with(described)
        assert (gen.retry, np.atleast_1d(gen.offset_std).tolist(), gen.noise_std) == want
    unknown = td.select_episodes(made["sim"], [0], tmp_path / "unknown", stage="imagine",
                                 params={"generator": "sim (aimed by hand)"})
    with pytest.raises(SystemExit) as refused:   # a generator it cannot rebuild: one error line, exit 2
        _imagined_with(unknown)
    assert refused.value.code == 2 and "not a sim generator this probe rebuilds" in capsys.readouterr().err


def test_the_a0_bench_loop_makes_only_the_anchor_frames_label_the_commanded_action(anchored, tmp_path):
    """bench_policy's demo-fail-narrow-retry-a0 diagnostic: the filter's kept corrections (kept
    aside as ``kept-idvm``) with frame 0's action set to ``action.commanded`` and every other frame,
    column and sidecar row unchanged; the other steps are the loop's own."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_policy import _loop_classes

    from tacodata.backends import resolve
    from tacodata.stages.imagine import imagine

    cls = _loop_classes()["demo-fail-narrow-retry-a0"]
    loop = object.__new__(cls)
    loop.log = lambda m: None

    def make(p):
        return imagine(anchored["anchored"], resolve("sim:retry"), resolve(anchored["model"]), out=p, k1=2, horizon=4,
                       seed=1, generator_spec="sim:retry", model_spec=anchored["model"])

    kept = loop._step("filter", tmp_path / "kept", make)
    first_try = td.open(tmp_path / "kept-idvm")
    f = kept.column("frame_index")
    a, a_idvm, cmd = kept.column("action"), first_try.column("action"), kept.column("action.commanded")
    np.testing.assert_array_equal(a[f == 0], cmd[f == 0])
    np.testing.assert_array_equal(a[f > 0], a_idvm[f > 0])
    assert not np.array_equal(a_idvm[f == 0], cmd[f == 0])   # the IDVM's first labels were not already these
    assert kept.episodes_sidecar.to_pylist() == first_try.episodes_sidecar.to_pylist()
    np.testing.assert_array_equal(kept.column("progress_pred"), first_try.column("progress_pred"))
    # an interrupted run (kept-idvm written, kept not) is finished from kept-idvm, not filtered again
    import shutil

    shutil.rmtree(tmp_path / "kept")
    again = loop._step("filter", tmp_path / "kept", lambda p: 1 / 0)
    np.testing.assert_array_equal(again.column("action"), a)
    # any other step is the loop's: it does not touch what it makes
    other = loop._step("label", tmp_path / "other", lambda p: td.select_episodes(first_try, [0], p, stage="label"))
    np.testing.assert_array_equal(other.column("action"), a_idvm[:other.num_frames])

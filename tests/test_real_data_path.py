"""A team's own recordings through `tacodata run` (Algorithm 1): an annotated set written by
lerobot itself (no simulator columns, keyframes in a JSON file), then one dataset of
outcome-only policy rollouts per iteration, the vtdit generator, two iterations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import tacodata.dataset as td

from .conftest import assert_user_error, load_lerobot
from .conftest import cli as run

LENGTH, SIZE = 24, 32


def write_with_lerobot(root: Path, n_demos: int, n_rollouts: int, seed: int, sidecar: str | None) -> list[dict]:
    """Episodes of the synthetic press-and-slide story written by ``LeRobotDataset``;
    ``sidecar``: None (none at all) or "outcome" (source and outcome only, as a team's
    conversion script would write for policy rollouts). Returns the ground truth per episode."""
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tacodata import synthetic
    from tacodata._quiet import quiet_video_stack
    from tacodata.dataset.layout import write_json
    from tacodata.dataset.sidecar import rows_to_table

    quiet_video_stack()
    feats = {k: {**v, "shape": tuple(v["shape"])} for k, v in synthetic.features(SIZE).items()}
    ds = LeRobotDataset.create("team/recordings", fps=10, features=feats, root=root, robot_type="fr3")
    truth = []
    for i, (cols, task, side) in enumerate(synthetic.episodes(n_demos, n_rollouts, length=LENGTH, size=SIZE,
                                                              seed=seed)):
        for t in range(LENGTH):
            ds.add_frame({**{k: np.asarray(v[t]) for k, v in cols.items()}, "task": task})
        ds.save_episode()
        truth.append({"episode_index": i, **side, "tactile": cols["observation.tactile"]})
    ds.finalize()
    if sidecar == "outcome":
        rows = [{"episode_index": r["episode_index"], "source": "rollout", "outcome": r["outcome"],
                 "failure_onset": -1, "keyframes": []} for r in truth]
        side_dir = root / "meta" / "tacodata"  # what a user's conversion script writes
        side_dir.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows_to_table(rows), side_dir / "episodes.parquet")
        write_json(side_dir / "robot.json", synthetic.ROBOT_JSON)
    return truth


RECIPE = """
name: team
subtasks: [grasp the eraser, wipe off the mark]
iterations: 2
data:
  path: annotated
  keyframes: annotated.keyframes.json
  rollouts:
{rollouts}
anchor: {{window: 2, eps: 0.05, max_anchors: 2}}
imagine: {{k1: 4, horizon: 4}}
calibrate: {{sources: [demo, rollout], quantile: 0.0, margin: 2.0, floor: 30.0, residual_margin: 100.0,
             noise_factor: 100.0}}  # wide: tiny G
filter: {{k2: 2, tau_p: -10}}
backends:
  value: {{type: idvm, train: {{steps: 20, batch_size: 16, image_size: 32, val_fraction: 0.0}}}}
  generator: {{type: vtdit, train: {{image_size: 16, dim: 32, depth: 1, heads: 2, tactile_hidden: 32,
                                    ae_channels: [8], latent_channels: 4, sample_steps: 4,
                                    steps: 30, ae_steps: 30, batch_size: 8, val_fraction: 0.0}}}}
"""
ROLLOUTS_1 = "    - rollouts-1"
ROLLOUTS_2 = "    - {path: rollouts-2, outcomes: rollouts-2.outcomes.json}"


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    base = tmp_path_factory.mktemp("team")
    annotated = write_with_lerobot(base / "annotated", 2, 3, seed=1, sidecar=None)
    kf = {"subtasks": 2, "episodes": [
        {"episode_index": r["episode_index"], "outcome": r["outcome"], "keyframes": r["keyframes"],
         "source": r["source"], **({"failure_onset": r["failure_onset"]} if r["outcome"] == "failure" else {})}
        for r in annotated]}
    (base / "annotated.keyframes.json").write_text(json.dumps(kf))
    r1 = write_with_lerobot(base / "rollouts-1", 0, 4, seed=2, sidecar="outcome")
    r2 = write_with_lerobot(base / "rollouts-2", 0, 4, seed=3, sidecar=None)
    (base / "rollouts-2.outcomes.json").write_text(json.dumps(
        {"episodes": [{"episode_index": r["episode_index"], "outcome": r["outcome"]} for r in r2]}))
    return base, {"annotated": annotated, "r1": r1, "r2": r2}


def test_two_iterations_of_outcome_only_rollouts(team):
    base, truth = team
    recipe = base / "team.yaml"
    # only iteration 1's rollouts exist yet: run finishes it and says what it needs next
    recipe.write_text(RECIPE.format(rollouts=ROLLOUTS_1))
    first = run("run", recipe, "-o", base / "out")
    assert first.returncode == 0, first.stderr
    assert "data.rollouts[1]" in first.stderr and not (base / "out/iter-2").exists()
    summary = json.loads((base / "out/summary.json").read_text())
    assert summary["pending"]["iteration"] == 2 and len(summary["iterations"]) == 1
    # the list extended, the rerun resumes from iteration 2
    recipe.write_text(RECIPE.format(rollouts=ROLLOUTS_1 + "\n" + ROLLOUTS_2))
    res = run("run", recipe, "-o", base / "out")
    assert res.returncode == 0, res.stderr
    assert "progress: reusing" in res.stderr and "idvm train: reusing" in res.stderr
    summary = json.loads((base / "out/summary.json").read_text())
    assert summary["pending"] is None and [s["iteration"] for s in summary["iterations"]] == [1, 2]
    assert all(s["generator"].startswith("vtdit:") for s in summary["iterations"])
    # every iteration scored rollouts that carried no onset; t* came from p̂
    for k in (1, 2):
        src = td.open(base / "out" / f"iter-{k}" / "progress")
        assert set(src.episodes_sidecar["failure_onset"].to_pylist()) == {-1}
        assert "progress" not in src.features
    kept = [s["kept"] for s in summary["iterations"]]
    assert sum(kept) >= 1, summary

    train = td.open(base / "out/iter-2/train")
    side = train.episodes_sidecar.to_pylist()
    real = [r for r in side if r["source"] != "imagined"]
    imagined = [r for r in side if r["source"] == "imagined"]
    # every source episode exactly once, in D_train's order: annotated, rollouts 1, rollouts 2
    expected = [*truth["annotated"], *truth["r1"], *truth["r2"]]
    assert len(real) == len(expected) == 5 + 4 + 4
    assert len(imagined) == sum(kept) == summary["iterations"][1]["train_imagined"]
    tactile = train.column("observation.tactile")
    for r, want in zip(real, expected, strict=True):
        np.testing.assert_array_equal(tactile[train.episode_slice(r["episode_index"])], want["tactile"])
        assert r["outcome"] == want["outcome"]
    y = train.column("advantage")
    for r in imagined:
        assert (y[train.episode_slice(r["episode_index"])] == 1).all()
    # lineage proves the aggregation: D_train(2) ← D_train(1) + labelled(2)
    parents = [p["path"] for p in train.lineage["parents"]]
    assert any(p.endswith("iter-1/train") for p in parents) and any(p.endswith("iter-2/labelled") for p in parents)
    # the value model was refitted between iterations on the annotated set + iteration 1's rollouts
    assert summary["iterations"][1]["value_model"].endswith("iter-1/refit/idvm")
    # lerobot's loader, with the history and chunk a policy asks for
    lr = load_lerobot(train.root, delta_timestamps={"observation.tactile": [-i / 10 for i in range(7, -1, -1)],
                                                    "action": [i / 10 for i in range(4)]})
    last_correction = imagined[-1]["episode_index"]
    item = lr[int(train.to_index[last_correction]) - 1]
    assert item["observation.tactile"].shape == (8, 12) and item["action"].shape == (4, 7)
    assert int(item["advantage"]) == 1 and int(item["episode_index"]) == last_correction


def test_check_prints_the_plan_and_writes_nothing(team):
    base, _ = team
    recipe = base / "check.yaml"
    recipe.write_text(RECIPE.format(rollouts=ROLLOUTS_1 + "\n" + ROLLOUTS_2))
    res = run("run", recipe, "-o", base / "planned", "--check")
    assert res.returncode == 0, res.stderr
    assert "iteration 2: rollouts" in res.stdout and "check: ok" in res.stdout
    assert not (base / "planned").exists()


def test_d_train_can_start_from_the_demos(team):
    """``d_train.start: demos`` (Algorithm 1's line 2, D_train ← D_demo): the annotated set's
    failures train the value model but never enter D_train; its demos do, with y = 1."""
    base, truth = team
    recipe = base / "demos.yaml"
    recipe.write_text(RECIPE.format(rollouts=ROLLOUTS_1).replace("iterations: 2", "iterations: 1")
                      + "d_train: {start: demos}\n")
    plan = run("run", recipe, "-o", base / "out-demos", "--check")
    assert plan.returncode == 0, plan.stderr
    assert "D_train(0): the annotated set's demonstrations" in plan.stdout
    res = run("run", recipe, "-o", base / "out-demos")
    assert res.returncode == 0, res.stderr
    train = td.open(base / "out-demos/iter-1/train")
    real = [r for r in train.episodes_sidecar.to_pylist() if r["source"] != "imagined"]
    demos = [r for r in truth["annotated"] if r["source"] == "demo"]
    expected = [*demos, *truth["r1"]]
    assert 0 < len(demos) < len(truth["annotated"]) and len(real) == len(expected)
    tactile, y = train.column("observation.tactile"), train.column("advantage")
    for r, want in zip(real, expected, strict=True):
        sl = train.episode_slice(r["episode_index"])
        np.testing.assert_array_equal(tactile[sl], want["tactile"])
        if want["source"] == "demo":
            assert r["source"] == "demo" and (y[sl] == 1).all()
    # the value model still trained on the whole annotated set, failures included
    idvm = json.loads((base / "out-demos/base/idvm/config.json").read_text())
    assert len(idvm["training"]["train_episodes"]) + len(idvm["training"]["val_episodes"]) == len(truth["annotated"])


def test_d_train_from_demos_needs_demos(team):
    base, truth = team
    kf = json.loads((base / "annotated.keyframes.json").read_text())
    for e in kf["episodes"]:
        e["source"] = "rollout"
    (base / "no-demos.keyframes.json").write_text(json.dumps(kf))
    recipe = base / "no-demos.yaml"
    recipe.write_text(RECIPE.format(rollouts=ROLLOUTS_1).replace("annotated.keyframes.json", "no-demos.keyframes.json")
                      + "d_train: {start: demos}\n")
    assert_user_error(run("run", recipe, "-o", base / "no-demos-out", "--check"), "d_train.start: demos needs")
    assert_user_error(run("run", recipe, "-o", base / "no-demos-out"), "d_train.start: demos needs")
    assert not (base / "no-demos-out").exists()


@pytest.mark.parametrize("edit,needle", [
    (lambda s: s.replace("rollouts-1", "rollouts-9"), "rollouts[0]"),
    (lambda s: s.replace("type: vtdit", "type: nonesuch"), "unknown backend 'nonesuch'"),
    (lambda s: s.replace("type: idvm, train:", "type: idvm, checkpoint: annotated, train:"),
     "backends.value.checkpoint"),
    (lambda s: s.replace("type: vtdit, train:", "type: remote, token: abc, train:"), "token never goes"),
])
def test_check_catches_bad_recipes(team, edit, needle):
    base, _ = team
    recipe = base / "bad.yaml"
    recipe.write_text(edit(RECIPE.format(rollouts=ROLLOUTS_1 + "\n" + ROLLOUTS_2)))
    assert_user_error(run("run", recipe, "-o", base / "bad-out", "--check"), needle)
    assert not (base / "bad-out").exists()


def test_remote_generator_served_by_tacodata_serve(team, tmp_path):
    """The GPU-host path: G₀ served by `tacodata serve` on 127.0.0.1 (with a token taken from an
    environment variable), named by the recipe as `remote`; the run curates through it."""
    import os
    import re
    import socket
    import subprocess
    import sys

    base, truth = team
    ckpt = base / "out/base/vtdit"
    if not ckpt.is_dir():  # the first test trains it; alone, train it here through the same recipe
        (base / "only1.yaml").write_text(RECIPE.format(rollouts=ROLLOUTS_1).replace("iterations: 2", "iterations: 1"))
        assert run("run", base / "only1.yaml", "-o", base / "out").returncode == 0
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "TACODATA_TOKEN": "t0ken", "TEAM_GPU_TOKEN": "t0ken"}
    server = subprocess.Popen([sys.executable, "-m", "tacodata.cli", "serve", f"vtdit:{ckpt}", "--port", str(port)],
                              stderr=subprocess.PIPE, text=True, env=env)
    try:
        said = ""
        while f":{port}" not in said and server.poll() is None:  # rich may wrap the line
            said += server.stderr.readline()
        assert re.search(rf"serving vtdit:.*http://127\.0\.0\.1:{port}", said.replace("\n", "")), said
        remote = (RECIPE.format(rollouts=ROLLOUTS_1 + "\n" + ROLLOUTS_2)
                  .replace("generator: {{type: vtdit,".replace("{{", "{"),
                           f"generator: {{type: remote, url: 'http://127.0.0.1:{port}', token_env: TEAM_GPU_TOKEN, ")
                  # the local run's U₀, so both runs anchor the same states
                  .replace("value: {type: idvm, train:", "value: {type: idvm, checkpoint: out/base/idvm, train:"))
        recipe = base / "remote.yaml"
        recipe.write_text(remote)
        res = subprocess.run([sys.executable, "-m", "tacodata.cli", "run", str(recipe), "-o", str(tmp_path / "r")],
                             capture_output=True, text=True, env=env, timeout=900)
        assert res.returncode == 0, res.stderr[-3000:]
    finally:
        server.terminate()
        server.wait(timeout=30)
    summary = json.loads((tmp_path / "r/summary.json").read_text())
    assert [s["generator"] for s in summary["iterations"]] == [f"remote:http://127.0.0.1:{port}"] * 2
    assert "t0ken" not in (tmp_path / "r/recipe.json").read_text()
    train = td.open(tmp_path / "r/iter-2/train")
    side = train.episodes_sidecar.to_pylist()
    assert sum(r["source"] != "imagined" for r in side) == 5 + 4 + 4
    assert sum(r["source"] == "imagined" for r in side) == sum(s["kept"] for s in summary["iterations"])
    # the same G₀, remote or local: iteration 1's candidates are the local run's
    local = td.open(base / "out/iter-1/candidates")
    served = td.open(tmp_path / "r/iter-1/candidates")
    np.testing.assert_array_equal(local.column("observation.tactile"), served.column("observation.tactile"))

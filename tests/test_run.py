"""tacodata run: two iterations of the loop on a tiny simulated recipe; resuming; recipe errors."""

from __future__ import annotations

import copy
import json
import re

import numpy as np
import pytest

import tacodata.dataset as td

from .conftest import assert_user_error, load_lerobot
from .conftest import cli as run

RECIPE = """
name: tiny
subtasks: [grasp the eraser, wipe off the mark]
iterations: 2
data:
  sim: {task: wipe_whiteboard, demos: 2, annotated: 3, rollouts: 3, size: 32, length: 30, seed: 3}
anchor: {window: 2, eps: 0.05, max_anchors: 2}
imagine: {k1: 3, horizon: 5}
calibrate: {margin: 0.5}
filter: {k2: 2, tau_p: -10}
label: {ratio: "1:1"}
backends:
  value: {type: idvm, train: {steps: 20, batch_size: 16, image_size: 32, val_fraction: 0.0}}
  generator: {type: sim}
"""


@pytest.fixture(scope="module")
def two_iterations(tmp_path_factory):
    base = tmp_path_factory.mktemp("run")
    (base / "tiny.yaml").write_text(RECIPE)
    res = run("run", base / "tiny.yaml", "-o", base / "out")
    assert res.returncode == 0, res.stderr
    return base, res


def test_two_iterations_write_every_version(two_iterations):
    base, res = two_iterations
    out = base / "out"
    for name in ("source", "annotated", "labelled"):
        assert td.is_dataset(out / "base" / name)
    assert (out / "base/idvm").is_dir() and (out / "base/bounds.json").is_file()
    for k in (1, 2):
        for name in ("source", "progress", "anchored", "labelled", "train"):
            assert td.open(out / f"iter-{k}" / name).lineage, (k, name)
    summary = json.loads((out / "summary.json").read_text())
    its = summary["iterations"]
    assert [s["iteration"] for s in its] == [1, 2] and summary["pending"] is None
    ann = td.open(out / "base/labelled")
    lab1, lab2 = td.open(out / "iter-1/labelled"), td.open(out / "iter-2/labelled")
    train = td.open(out / "iter-2/train")
    # D_train(2) = D_train(0) + labelled(1) + labelled(2): the annotated set enters once
    assert train.num_episodes == ann.num_episodes + lab1.num_episodes + lab2.num_episodes == its[1]["train_episodes"]
    np.testing.assert_array_equal(train.column("advantage"), np.concatenate(
        [ann.column("advantage"), lab1.column("advantage"), lab2.column("advantage")]))
    sources = train.episodes_sidecar["source"].to_pylist()
    assert sources.count("demo") == 2  # demonstrations only once
    assert sources.count("rollout") == 3 + 3 + 3  # annotated + two iterations' rollouts
    # each iteration's rollouts carry only their outcome; t* comes from p̂
    for k in (1, 2):
        side = td.open(out / f"iter-{k}/source").episodes_sidecar.to_pylist()
        assert [r["source"] for r in side] == ["rollout"] * 3
        assert all(r["keyframes"] == [] and r["failure_onset"] == -1 for r in side)
        assert "progress" not in td.open(out / f"iter-{k}/progress").features
    # t* of the annotated set is its annotated onset
    side = ann.episodes_sidecar.to_pylist()
    y = ann.column("advantage")
    for r in side:
        if r["outcome"] == "failure":
            seg = y[ann.episode_slice(r["episode_index"])]
            assert seg[:r["failure_onset"]].all() and not seg[r["failure_onset"]:].any()
    assert sum(s["kept"] for s in its) >= 1, its  # the checks below must not be vacuous
    imagined = [i for i, s in enumerate(sources) if s == "imagined"]
    assert len(imagined) == its[1]["train_imagined"] >= 1
    adv = train.column("advantage")
    assert all((adv[train.episode_slice(i)] == 1).all() for i in imagined)
    for k in (1, 2):
        if its[k - 1]["kept"]:
            kept = td.open(out / f"iter-{k}/kept")
            assert kept.sidecar("verdicts").num_rows == its[k - 1]["candidates"]
    # iteration k's tactile bounds count the annotated set and the rollouts of iterations 1..k, and
    # iteration k's filter checked its candidates against them
    n_ann = td.open(out / "base/annotated").num_episodes
    for k in (1, 2):
        doc = json.loads((out / f"iter-{k}/bounds.json").read_text())
        assert doc["source"]["also"] == [str((out / f"iter-{j}/source").resolve()) for j in range(1, k + 1)]
        assert doc["source"]["episodes"] == its[k - 1]["bounds_episodes"] == n_ann + 3 * k
        if its[k - 1]["kept"]:
            used = td.open(out / f"iter-{k}/kept").lineage["params"]["bounds"]
            assert used["also"] == doc["source"]["also"]
    # the value model of iteration 2 is refitted on the annotated set + iteration 1's rollouts
    assert its[1]["value_model"] == f"idvm:{out / 'iter-1/refit/idvm'}"
    refit = td.open(out / "iter-1/refit/value-data")
    assert refit.num_episodes <= 5 + 3 and "progress" in refit.features
    lr = load_lerobot(train.root, delta_timestamps={"observation.tactile": [-i / 10 for i in range(7, -1, -1)],
                                                    "action": [i / 10 for i in range(30)]})
    item = lr[len(lr) - 1]
    assert item["observation.tactile"].shape == (8, 12) and item["action"].shape == (30, 7)
    assert "advantage" in item


def test_rerun_resumes_without_redoing(two_iterations):
    base, _ = two_iterations
    before = {p: td.open(p).lineage["id"] for p in sorted((base / "out").glob("*/*")) if td.is_dataset(p)}
    res = run("run", base / "tiny.yaml", "-o", base / "out")
    assert res.returncode == 0, res.stderr
    # nothing is made again: every step reports its reused output, none a new one ("name: 1.2 s → path")
    made = [line for line in res.stderr.splitlines() if re.search(r": \d+\.\d s →", line)]
    assert not made, made
    # base (source, annotate, label, calibrate, idvm) and per iteration at least rollouts, calibrate, progress,
    # anchor, label, aggregate (imagine and filter too where there were anchors), the refit between the two
    n_anchored = sum(td.open(base / "out" / f"iter-{k}" / "anchored").sidecar("anchors").num_rows > 0 for k in (1, 2))
    assert res.stderr.count("reusing") >= 5 + 2 * 6 + 1 + 2 * n_anchored
    after = {p: td.open(p).lineage["id"] for p in before}
    assert after == before


def _snapshot(out):
    return {p: p.stat().st_mtime_ns for p in sorted(out.rglob("*")) if p.is_file()}


def test_rerun_with_a_changed_stage_option_is_refused(two_iterations):
    """A rerun reuses every finished version as it is, so a changed stage option would mix two
    recipes' outputs in one run: refused, nothing written, with the key that changed."""
    base, _ = two_iterations
    out = base / "out"
    before = _snapshot(out)
    changed = base / "changed.yaml"
    changed.write_text(RECIPE.replace('label: {ratio: "1:1"}', 'label: {ratio: "1:1", before_onset: 0}'))
    assert_user_error(run("run", changed, "-o", out), "was made with another recipe",
                      "label.before_onset: 1 → 0", "recipe.json")
    assert_user_error(run("run", changed, "-o", out, "--check"), "label.before_onset: 1 → 0")
    changed.write_text(RECIPE.replace("imagine: {k1: 3, horizon: 5}", "imagine: {k1: 4, horizon: 6}"))
    assert_user_error(run("run", changed, "-o", out), "imagine.horizon: 5 → 6", "(and 1 more)")
    assert _snapshot(out) == before


def test_rerun_with_only_threads_or_name_changed_resumes(two_iterations):
    base, _ = two_iterations
    same = base / "same.yaml"
    same.write_text(RECIPE.replace("name: tiny", "name: tiny-renamed").replace(
        "val_fraction: 0.0}", "val_fraction: 0.0, threads: 2}"))
    res = run("run", same, "-o", base / "out", "--iterations", "2")
    assert res.returncode == 0, res.stderr
    assert not [line for line in res.stderr.splitlines() if re.search(r": \d+\.\d s →", line)]


def test_damaged_recipe_json_is_an_error_not_a_fresh_start(tmp_path):
    (tmp_path / "tiny.yaml").write_text(RECIPE)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "recipe.json").write_text("{not json")
    res = run("run", tmp_path / "tiny.yaml", "-o", tmp_path / "out", "--check")
    assert_user_error(res, "recipe.json: not valid JSON")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["recipe.json"]


def test_recipe_changes_lets_the_rollouts_grow_only_at_the_end():
    from tacodata.recipe import DEFAULTS, merge_recipe, recipe_changes

    old = merge_recipe(DEFAULTS, {"name": "x", "data": {"path": "/a", "rollouts": [{"path": "/r1"}]}})
    grown = merge_recipe(old, {"data": {"rollouts": [{"path": "/r1"}, {"path": "/r2"}]}})
    assert recipe_changes(old, grown) == []
    swapped = merge_recipe(old, {"data": {"rollouts": [{"path": "/r9"}, {"path": "/r2"}]}})
    assert recipe_changes(old, swapped)[0].startswith("data.rollouts:")
    # a key an older recipe.json lacks is unchanged while the rerun keeps its default
    older = copy.deepcopy(old)
    del older["label"]["before_onset"]
    assert recipe_changes(older, old) == []
    negative = merge_recipe(old, {"label": {"before_onset": 0}})
    assert recipe_changes(older, negative) == ["label.before_onset: (unset) → 0"]


def test_recipe_errors(tmp_path):
    bad = tmp_path / "r.yaml"
    bad.write_text("name: x\nsubtasks: [a]\ndata: {path: ../elsewhere}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "escapes the recipe's directory")
    bad.write_text("name: x\nsubtasks: [a]\ndata: {sim: {task: fly}}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "data")
    bad.write_text("name: x\nsubtasks: [a]\ndata: {path: /abs}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "relative")
    bad.write_text("name: [\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "not valid YAML")
    assert_user_error(run("run", tmp_path / "none.yaml", "-o", tmp_path / "o"), "file not found")
    bad.write_text("name: x\nsubtasks: [a]\ndata: {sim: {task: insert}, rollouts: [r1]}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "data")
    sim = "name: x\nsubtasks: [a]\ndata: {sim: {task: insert}}\n"
    bad.write_text(sim + "backends: {generator: {type: warp}}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "backends.generator.type: unknown backend 'warp'")
    bad.write_text(sim + "backends: {generator: {type: remote, url: 'http://h:1', token: s3cret}}\n")
    res = run("run", bad, "-o", tmp_path / "o")
    assert_user_error(res, "token never goes in a recipe")
    assert "s3cret" not in res.stderr
    bad.write_text(sim + "backends: {generator: {type: remote, url: 'http://h:1', token_env: TACO_NO_SUCH_VAR}}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "TACO_NO_SUCH_VAR is not set")
    bad.write_text(sim + "backends: {generator: {type: remote}}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o"), "needs url")
    bad.write_text(sim + "backends: {generator: {type: sim, arg: aimm}}\n")   # a misspelt option: before any work
    res = run("run", bad, "-o", tmp_path / "o", "--check")
    assert_user_error(res, "backends.generator", "'aimm' is neither a task")
    # a bad stage parameter names the recipe key, not a CLI option
    bad.write_text(sim + "filter: {workspace: [0.8, 0.2, -0.4, 0.4, 0, 0.6]}\n")
    res = run("run", bad, "-o", tmp_path / "o")
    assert_user_error(res, "r.yaml: filter.workspace must be", "min < max")
    assert "--workspace" not in res.stderr
    bad.write_text(sim + "d_train: {start: everything}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o", "--check"), "d_train")
    bad.write_text(sim + "anchor: {eps: .inf}\n")
    assert_user_error(run("run", bad, "-o", tmp_path / "o", "--check"), "anchor.eps must be finite")
    assert not (tmp_path / "o").exists()


def test_shipped_recipes_validate():
    from pathlib import Path

    from tacodata.loop import load_recipe

    paths = sorted((Path(__file__).parents[1] / "recipes").glob("*.yaml"))
    names = {p.stem for p in paths}
    assert {"wipe_whiteboard_sim", "insert_sim", "insert_flower", "wipe_whiteboard", "twist_bottle_cap",
            "play_xylophone", "toast_bread", "move_hanoi_rings"} <= names
    for p in paths:
        r = load_recipe(p)
        assert r["subtasks"] and r["imagine"]["k1"] >= 1
    paper = load_recipe(Path(__file__).parents[1] / "recipes/play_xylophone.yaml")
    assert len(paper["subtasks"]) == 4 and paper["imagine"] == {"k1": 32, "horizon": 48, "seed": 0}
    for p in paths:
        r = load_recipe(p)
        if "path" in r["data"]:  # the paper's tasks: two iterations, one rollouts dataset each
            assert r["iterations"] == 2 and len(r["data"]["rollouts"]) == 2, p


def test_ray_runner_gives_identical_outputs(two_iterations):
    """The same recipe with imagine and filter work on a local Ray instance (started by the run)."""
    base, _ = two_iterations
    res = run("run", base / "tiny.yaml", "-o", base / "ray", "--runner", "ray")
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    for k in (1, 2):
        for name in ("candidates", "kept", "labelled"):
            a, b = base / "out" / f"iter-{k}" / name, base / "ray" / f"iter-{k}" / name
            if not a.exists():
                assert not b.exists()
                continue
            da, db = td.open(a), td.open(b)
            for col in ("observation.tactile", "observation.state", "action"):
                np.testing.assert_array_equal(da.column(col), db.column(col))
            assert da.episodes_sidecar.to_pylist() == db.episodes_sidecar.to_pylist()
    np.testing.assert_array_equal(td.open(base / "out/iter-2/train").column("advantage"),
                                  td.open(base / "ray/iter-2/train").column("advantage"))
    assert_user_error(run("run", base / "tiny.yaml", "-o", base / "x", "--runner", "spark"), "unknown runner")


def test_lerobot_train_runs_on_the_training_set(two_iterations, tmp_path):
    """lerobot's own trainer (ACT, CPU, offline) takes a few steps on the aggregated set."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    base, _ = two_iterations
    exe = Path(sys.executable).parent / "lerobot-train"
    cmd = [str(exe), "--dataset.repo_id=local/train", f"--dataset.root={base / 'out/iter-2/train'}",
           "--policy.type=act", "--policy.device=cpu", "--policy.pretrained_backbone_weights=null",
           "--policy.push_to_hub=false", "--wandb.enable=false", "--steps=2", "--batch_size=2", "--num_workers=0",
           "--save_checkpoint=false", f"--output_dir={tmp_path / 'act'}", "--log_freq=1"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"})
    log = res.stdout + res.stderr
    assert res.returncode == 0, log[-3000:]
    assert "step:2" in log and "End of training" in log


def test_run_killed_mid_imagine_resumes_to_the_same_result(tmp_path):
    """SIGKILL `tacodata run` while imagine is writing units; the rerun reuses them and matches a clean run."""
    import os
    import signal
    import subprocess
    import sys
    import time

    recipe = tmp_path / "r.yaml"
    recipe.write_text(RECIPE.replace("iterations: 2", "iterations: 1").replace("k1: 3", "k1: 8"))
    args = [sys.executable, "-m", "tacodata.cli", "run", str(recipe), "-o"]
    clean = subprocess.run(args + [str(tmp_path / "clean")], capture_output=True, text=True, timeout=900)
    assert clean.returncode == 0, clean.stderr
    work = tmp_path / "killed" / "iter-1" / ".candidates.work"
    proc = subprocess.Popen(args + [str(tmp_path / "killed")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline and not list(work.glob("*.npz")) and proc.poll() is None:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    units = {u: u.stat().st_mtime_ns for u in work.glob("*.npz")}
    assert units, "the run finished or stalled before imagine wrote a unit"
    assert not (tmp_path / "killed" / "iter-1" / "candidates").exists()
    res = subprocess.run(args + [str(tmp_path / "killed")], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr
    assert "reusing" in res.stderr
    for name in ("candidates", "labelled"):
        a, b = td.open(tmp_path / "clean/iter-1" / name), td.open(tmp_path / "killed/iter-1" / name)
        for col in ("observation.tactile", "action", "progress_pred"):
            np.testing.assert_array_equal(a.column(col), b.column(col))
        assert a.episodes_sidecar.to_pylist() == b.episodes_sidecar.to_pylist()


def test_policy_loop_closes(tmp_path):
    """Algorithm 1 with the policy: π₀ warm-started on the demos, π_{k−1} deployed for iteration
    k's rollouts, π_k trained by CFG-RL on D_train(k) from π_{k−1}, every π evaluated on held-out
    scenes; the summary holds the success per iteration."""
    recipe = tmp_path / "p.yaml"
    policy = ("policy: {train: {steps: 3, batch_size: 8}, "
              "warm_start_options: {tactile_dropout: 0.8, contact_action_steps: 1}, eval: {episodes: 2}}\n")
    recipe.write_text(RECIPE.replace("backends:", policy + "backends:")
                      .replace("type: idvm, train:", "type: idvm, refit: none, train:"))
    res = run("run", recipe, "-o", tmp_path / "out")
    assert res.returncode == 0, res.stderr
    out = tmp_path / "out"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["base_policy"]["policy"] == str(out / "base/policy")
    assert summary["base_policy"]["policy_eval_episodes"] == 2
    its = summary["iterations"]
    for k, s in enumerate(its, start=1):
        assert s["policy"] == str(out / f"iter-{k}/policy") and 0.0 <= s["policy_success"] <= 1.0
        assert s["rollout_policy"] == str(out / ("base/policy" if k == 1 else f"iter-{k - 1}/policy"))
        assert len(json.loads((out / f"iter-{k}/eval.json").read_text())["per_episode"]) == 2
    # iteration 2's rollouts were collected by π_1
    lineage = td.open(out / "iter-2/source").lineage
    assert lineage["params"]["policy"].endswith("iter-1/policy"), lineage["params"]
    # π₀ was trained on the demos alone, with y = 1
    demos = td.open(out / "base/demos")
    assert set(demos.episodes_sidecar["source"].to_pylist()) == {"demo"} and demos.column("advantage").all()
    assert "π₀ (warm start on the demos)" in res.stdout and "π_k success" in res.stdout
    # warm_start_options are π₀'s alone (the plan says so): post-training sees the tactile channel whole
    printed = " ".join((res.stderr + res.stdout).split())             # the plan line may wrap
    assert "π₀ warm-started on the demos (tactile_dropout=0.8, contact_action_steps=1)" in printed
    config = {p: json.loads((out / p / "policy/config.json").read_text()) for p in ("base", "iter-1", "iter-2")}
    assert config["base"]["tactile_dropout"] == 0.8 and config["iter-1"]["tactile_dropout"] == 0.0
    # an inference option of π₀ carries on: every policy the loop deploys re-plans in contact
    assert [config[p]["contact_action_steps"] for p in config] == [1, 1, 1]


def test_policy_options_are_checked_before_any_work(tmp_path):
    """An unknown policy option in policy.train.options or policy.warm_start_options is a recipe
    error (one line, exit 2) before the loop writes anything."""
    cases = [("train: {steps: 3, options: {tactile_dropot: 0.8}}", "unknown policy option 'tactile_dropot'"),
             ("warm_start_options: {tactile_dropot: 0.8}", "unknown policy option 'tactile_dropot'"),
             ("warm_start_options: {tactile_dropout: 1.5}", "tactile_dropout must be in [0, 1], got 1.5"),
             ("train: {options: {tactile_noise: -1}}", "tactile_noise must be >= 0")]
    for section, message in cases:
        recipe = tmp_path / "p.yaml"
        recipe.write_text(RECIPE.replace("backends:", f"policy: {{{section}}}\n" + "backends:"))
        out = tmp_path / "out"
        assert_user_error(run("run", recipe, "-o", out), message,
                          "warm_start_options" if "warm" in section else "policy.train.options")
        assert not out.exists()

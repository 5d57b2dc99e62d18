"""tacodata demo --quick: the README's first command, end to end."""

from __future__ import annotations

import json

import tacodata.dataset as td

from .conftest import cli, load_lerobot


def test_quick_demo_writes_the_loop_and_its_summary(tmp_path):
    out = tmp_path / "demo"
    res = cli("demo", "--quick", "-o", out)
    assert res.returncode == 0, res.stderr
    text = " ".join(res.stdout.split())
    for row in ("annotated set", "rollouts", "anchors", "candidates", "kept", "filter drops", "replay pass",
                "training set"):
        assert row in text, row
    summary = json.loads((out / "summary.json").read_text())["iterations"][0]
    train = td.open(out / "iter-1/train")
    assert summary["train_episodes"] == train.num_episodes and summary["kept"] >= 1
    assert 0.0 <= summary["replay_pass"] <= 1.0 and summary["replayed"] == min(summary["kept"], 16)
    assert (out / "tacodata-demo.rrd").stat().st_size > 0
    load_lerobot(train.root)
    # a second run into the same directory is refused and leaves it as it was
    before = sorted(p.name for p in out.iterdir())
    res = cli("demo", "--quick", "-o", out)
    assert res.returncode == 2 and "already exists" in res.stderr
    assert sorted(p.name for p in out.iterdir()) == before


def test_every_demo_recipe_is_a_complete_plan(tmp_path):
    """The full demo (the README's first command) runs a recipe built in code: it must get the
    same defaults as a recipe file (it once lacked data.sim.length and crashed at once)."""
    from tacodata.demo import demo_recipe
    from tacodata.loop import Loop
    from tacodata.recipe import SIM_DEFAULTS, plan

    for quick in (False, True):
        for policy in (False, True):
            loop = Loop(demo_recipe(quick, 0, policy), tmp_path / "never")
            assert set(SIM_DEFAULTS) <= set(loop.r["data"]["sim"])
            lines = plan(loop.r, tmp_path / "never")
            assert any(line.startswith("iteration 1:") for line in lines)
            assert any(line.startswith("policy:") for line in lines) == policy
    assert not (tmp_path / "never").exists()

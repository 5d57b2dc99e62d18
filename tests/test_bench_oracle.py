"""The policy benchmark's ``oracle`` diagnostic row: its progress column must put the anchor
stage's t* at the simulator's true onset under the recipe's rule, a stall rule (ε > 0) or the
wipe recipe's drop rule (ε = −0.3). Until session 9 it was flat after the onset, which a drop
rule never fires on, so the row ran with no anchor at all."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from bench_policy import oracle_progress  # noqa: E402

from tacodata.stages.anchor import candidate_set  # noqa: E402


@pytest.mark.parametrize("window,eps", [(3, -0.3), (5, 0.01), (3, 0.01), (4, -0.5), (8, -0.3), (2, 0.05)])
def test_oracle_column_puts_t_star_at_the_true_onset(window, eps):
    for n in (30, 45, 90, 200):
        for onset in range(1, n - window):
            a = candidate_set(oracle_progress(n, onset, window, eps), window, eps)
            assert a.size and a[0] == onset, (n, onset, a[:3])
            assert np.array_equal(a, np.arange(onset, n - window))     # and the rest after it
        assert candidate_set(oracle_progress(n, -1, window, eps), window, eps).size == 0   # no onset, no anchor


def test_an_open_filter_stays_open_across_iterations(tmp_path):
    """The vision-only, DreamGen-like and no-filter rows open every tactile bound. The loop
    recalibrates the bounds per iteration on the rollouts; those rows must not get them back."""
    from bench_policy import PROFILES, _loop_classes, open_bounds, recipe_for

    bench = _loop_classes()["bench"]
    recipe = recipe_for("wipe_whiteboard", 0, PROFILES["quick"], threads=1, row="vision")
    base = open_bounds({"channels": [f"c{i}" for i in range(12)], "min": [0.0] * 12, "max": [1.0] * 12,
                        "max_change": [1.0] * 12})
    assert "rollout" in recipe["calibrate"]["sources"]     # the plain loop would recalibrate here
    loop = bench(recipe, tmp_path / "row", open_filter=True)
    assert loop._bounds(tmp_path / "row/iter-1", None, [], base) is base
    assert not (tmp_path / "row/iter-1/bounds.json").exists()


def _frames(n, lift=None, lost=None, contact=()):
    """Per-frame simulator metrics of an insert episode: lifted from ``lift``, let go at ``lost``,
    peg–block contact at the frames in ``contact``."""
    out = []
    for t in range(n):
        held = lift is not None and t >= lift and (lost is None or t < lost)
        out.append({"grasped": held, "object": [0.45, -0.15, 0.04 + (0.05 if held else 0.0)],
                    "contact": t in contact, "hole_error": 0.1, "peg_bottom": 0.08, "hole_z": 0.0,
                    "lateral_force": 0.0})
    return out


def test_a_drop_after_contact_is_a_contact_failure():
    """The breakdown calls a drop that follows peg–block contact a contact failure, a drop in free
    air an imitation one, and an episode never lifted ``no grasp``."""
    from bench_policy import failure_class

    def cls(ok=False, **kw):
        return failure_class("insert_grip", _frames(45, **kw), ok)

    assert cls() == "no grasp"
    assert cls(lift=18, lost=30) == "dropped"
    assert cls(lift=18, lost=30, contact={28}) == "dropped at contact (contact)"
    assert cls(lift=18, lost=30, contact={35}) == "dropped"          # the contact came after the loss
    assert cls(True, lift=18, lost=30, contact={28}) == "success"


@pytest.mark.parametrize("row", ["demo-fail-zero", "rft", "taco-sim", "demo-start", "demo-fail-zero-retry"])
def test_a_regularised_row_differs_from_its_row_only_in_its_post_training_options(row):
    """ROW-reg is ROW with π₀'s tactile dropout and noise kept in post-training: the same data,
    labels and D_train(0); its policy options are TacoConfig's."""
    from bench_policy import PROFILES, recipe_for

    from tacodata.policy.configuration_taco import TacoConfig

    plain = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row=row)
    reg = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row=row + "-reg")
    cfg = TacoConfig()
    assert reg["policy"]["train"].pop("options") == {"tactile_dropout": cfg.tactile_dropout,
                                                      "tactile_noise": cfg.tactile_noise}
    assert cfg.tactile_dropout > 0 and cfg.tactile_noise > 0
    assert "options" not in plain["policy"]["train"]
    assert reg["name"] == plain["name"].replace(row, row + "-reg")
    reg["name"] = plain["name"]
    assert reg == plain


def test_a_training_draw_differs_from_its_row_only_in_the_post_training_seed():
    """--draw K: the same data and labels, π_k trained with seed S + DRAW_SEED_STEP·K."""
    from bench_policy import DRAW_SEED_STEP, PROFILES, recipe_for

    plain = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-zero-reg")
    drawn = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-zero-reg", draw=3)
    assert plain["policy"]["train"]["seed"] == 2
    assert drawn["policy"]["train"].pop("seed") == 2 + 3 * DRAW_SEED_STEP
    assert drawn["name"] == plain["name"] + "-draw3"
    plain["policy"]["train"].pop("seed")
    drawn["name"] = plain["name"]
    assert drawn == plain


def test_guidance_sets_the_w_every_policy_is_trained_with_and_nothing_else(tmp_path):
    """--guidance W: the recipe's policy.train.guidance (what π_k is deployed and evaluated at), a
    recipe the validator accepts; without it the recipe is unchanged; w < 1 is refused, nothing written."""
    import json
    import subprocess

    import yaml
    from bench_policy import PROFILES, recipe_for

    from tacodata.recipe import load_recipe

    plain = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="demo-fail-zero-reg")
    guided = recipe_for("insert_grip_hold", 0, {**PROFILES["main"], "guidance": 2.0}, threads=1,
                        row="demo-fail-zero-reg")
    guided_full = json.loads(json.dumps(guided))
    guided_full["data"].pop("rollouts")  # complete()'s default, not a file's key
    assert "guidance" not in plain["policy"]["train"]
    assert guided["policy"]["train"].pop("guidance") == 2.0
    assert guided == plain
    path = tmp_path / "guided.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in guided_full.items() if not k.startswith("_")}))
    assert load_recipe(path)["policy"]["train"]["guidance"] == 2.0

    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_policy.py"
    cmd = [sys.executable, str(bench), "--guidance", "0.5", "--rows", "taco-sim", "--out", str(tmp_path / "out")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--guidance" in res.stderr.splitlines()[-1]
    assert not (tmp_path / "out").exists()


def test_a_rerun_with_another_recipe_is_one_error_line_and_changes_nothing(tmp_path):
    """A later command on an --out made with other options (here --steps) stops at the rows'
    recipe check: one error line, exit 2, the row's recipe.json as it was, no results.json."""
    import json
    import subprocess

    from bench_policy import PROFILES, recipe_for

    out = tmp_path / "out"
    row = out / "insert_grip_hold" / "seed-0" / "taco-sim"
    row.mkdir(parents=True)
    made = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="taco-sim")
    (row / "recipe.json").write_text(json.dumps(made, indent=2))
    before = (row / "recipe.json").read_bytes()
    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_policy.py"
    cmd = [sys.executable, str(bench), "--rows", "taco-sim", "--steps", "3200", "--tasks", "insert_grip_hold",
           "--seeds", "0", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    last = res.stderr.strip().splitlines()[-1]
    assert res.returncode == 2, res.stderr[-2000:]
    assert last.startswith("error: ") and "policy.train.steps: 800 → 3200" in last, last
    assert "Traceback" not in res.stderr
    assert (row / "recipe.json").read_bytes() == before
    assert not (out / "results.json").exists()


def test_a_draw_of_a_row_that_makes_its_own_base_policy_is_refused(tmp_path):
    """taco-sim and vision train π₀ themselves: another draw of them would not share π₀."""
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_policy.py"
    cmd = [sys.executable, str(bench), "--draw", "1", "--rows", "taco-sim", "--out", str(tmp_path / "out")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--draw" in res.stderr.splitlines()[-1]
    assert not (tmp_path / "out").exists()


def test_the_vision_counterpart_of_demo_fail_zero_has_no_tactile_and_its_labels():
    """vision-demo-fail-zero: the vision row's recipe (no tactile in the IDVM or the policy) with
    demo-fail-zero's D_train(0) and failure labels, nothing else."""
    from bench_policy import PROFILES, recipe_for

    vision = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="vision")
    row = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="vision-demo-fail-zero")
    assert row["backends"]["value"]["train"]["use_tactile"] is False
    assert row["policy"]["train"]["use_tactile"] is False
    assert row["d_train"] == {"start": "demos"} != vision.get("d_train")
    assert row["label"]["before_onset"] == 0 != vision["label"].get("before_onset", 1)
    row["d_train"], row["label"]["before_onset"] = vision.get("d_train"), vision["label"].get("before_onset", 1)
    row["name"] = vision["name"]
    assert row == vision


def test_the_retry_row_is_demo_fail_zero_with_the_re_timed_expert_and_nothing_else():
    """demo-fail-zero-retry: demo-fail-zero's D_train(0), labels and training, its corrections
    imagined by sim:retry (the expert lifts off a jam and re-inserts), a generator the backend
    registry builds with retry on."""
    from bench_policy import PROFILES, recipe_for

    from tacodata.recipe import build_backend

    plain = recipe_for("insert_grip_hold", 3, PROFILES["main"], threads=1, row="demo-fail-zero-reg")
    retry = recipe_for("insert_grip_hold", 3, PROFILES["main"], threads=1, row="demo-fail-zero-retry-reg")
    assert retry["backends"]["generator"].pop("arg") == "retry" and "arg" not in plain["backends"]["generator"]
    assert build_backend({**retry["backends"]["generator"], "arg": "retry"}).retry is True
    assert build_backend(plain["backends"]["generator"]).retry is False
    retry["name"] = plain["name"]
    assert retry == plain


def test_w_of_and_w_grid_refuse_bad_input_and_write_nothing(tmp_path):
    """--w-of names row directories whose π₂ exists and --w-grid numbers: a missing row, a bad
    number, or either without the w row is one error line before any work."""
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_policy.py"
    out = tmp_path / "out"
    for extra in (
        ["--rows", "w", "--w-of", "demo-fail-zero-reg.draw1"],   # no π₂ there
        ["--rows", "taco-sim", "--w-of", "demo-fail-zero"],      # no w row
        ["--rows", "w", "--w-of", "base"],                       # π₀ has no π₂
        ["--rows", "w", "--w-grid", "2,x"],                      # not a number
        ["--rows", "taco-sim", "--w-grid", "4"],                 # no w row
    ):
        res = subprocess.run([sys.executable, str(bench), *extra, "--tasks", "insert_grip_hold", "--seeds", "0",
                              "--out", str(out)], capture_output=True, text=True, timeout=120)
        assert res.returncode == 2 and "--w-" in res.stderr.splitlines()[-1], res.stderr
    assert not out.exists()


def test_a_w_grid_over_any_row_is_collected_and_tabled_under_that_row(tmp_path):
    """--w-of ROW.drawK writes ROW.drawK/ablation-w/wW.json; --collect reads it back under its own
    key and the table names the row and its draw, apart from taco-sim's grid."""
    import json

    from bench_policy import W_FIELDS, W_GRID, collect, table

    seed_dir = tmp_path / "insert_grip_hold" / "seed-0"
    for row, rate in (("taco-sim", 0.2), ("demo-fail-zero-reg.draw1", 0.5)):
        (seed_dir / row / "ablation-w").mkdir(parents=True)
        for w in (*W_GRID, 4.0):  # --w-grid may go past the grid
            doc = {"success_rate": rate + w / 100, "wilson95": [0.0, 1.0], "task_score": rate, "episodes": 200,
                   "classes": {"success": 100}}
            assert set(doc) == set(W_FIELDS)
            (seed_dir / row / "ablation-w" / f"w{w}.json").write_text(json.dumps(doc))
    res = collect(tmp_path)["insert_grip_hold"]["0"]
    assert res["w"]["3.0"]["success_rate"] == pytest.approx(0.23)
    assert res["w:demo-fail-zero-reg.draw1"]["1.0"]["success_rate"] == pytest.approx(0.51)
    md = table({"insert_grip_hold": {"0": res}}, 200)
    assert "| ablation: TACO (sim) π₂ at w = 3.0 | 2 | 0.230" in md
    assert "| ablation: `demo-fail-zero-reg` (training draw 1) π₂ at w = 1.0 | 2 | 0.510" in md
    assert md.index("w = 3.0 | 2 | 0.530") < md.index("w = 4.0 | 2 | 0.540")


def test_the_clean_retry_diagnostic_on_the_best_row_changes_the_corrections_alone():
    """demo-fail-clean-retry: demo-fail-zero's recipe (D_train(0), labels, training) to the letter;
    its loop imagines the clean-retry row's corrections: the expert re-timed, the generator's spread
    nearly removed, the commanded actions as labels."""
    from bench_policy import CLEAN_SPREAD, PROFILES, _loop_classes, recipe_for

    plain = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-zero-reg")
    clean = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-clean-retry-reg")
    clean["name"] = plain["name"]
    assert clean == plain
    classes = _loop_classes()
    cls = classes["demo-fail-clean-retry"]
    assert cls is classes["clean-retry"] and cls.retry is True
    assert issubclass(cls, classes["commanded"]) and CLEAN_SPREAD[0] < 0.006


def test_the_clean_diagnostics_halves_each_keep_one_of_its_two_changes():
    """demo-fail-narrow-retry: the clean-retry spread with the IDVM's action labels (its loop is
    not a commanded one); demo-fail-commanded-retry: sim:retry at the generator's default spread
    with the commanded actions. Both keep demo-fail-zero's recipe otherwise; the clean row is both."""
    from bench_policy import PROFILES, _loop_classes, recipe_for

    plain = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row="demo-fail-zero-reg")
    retry = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row="demo-fail-zero-retry-reg")
    narrow = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row="demo-fail-narrow-retry-reg")
    commanded = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row="demo-fail-commanded-retry-reg")
    narrow["name"], commanded["name"], retry["name"] = plain["name"], plain["name"], plain["name"]
    assert narrow == plain and commanded == retry
    classes = _loop_classes()
    half, labels = classes["demo-fail-narrow-retry"], classes["demo-fail-commanded-retry"]
    clean = classes["clean-retry"]
    assert half.retry is True and not issubclass(half, classes["commanded"])
    assert labels is classes["commanded"] and "_generator" not in vars(labels)
    assert issubclass(clean, half.__mro__[1]) and issubclass(clean, labels)
    # the narrow loop's generator is the clean row's: same spread, same retry (no loop state needed)
    a, b = half._generator(object.__new__(half), None, None), clean._generator(object.__new__(clean), None, None)
    assert a[0] == b[0] and (a[1].offset_std, a[1].noise_std, a[1].retry) == (b[1].offset_std, b[1].noise_std, True)


def test_the_k32_row_is_the_retry_row_with_algorithm_1s_k1_and_nothing_else():
    """demo-fail-zero-retry-k32: demo-fail-zero-retry's recipe with K1 = 32 candidates per anchor
    (the paper's), K2 as the profile's: the filter ranks four times as many per anchor."""
    from bench_policy import PAPER_K1, PROFILES, recipe_for

    retry = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-zero-retry-reg")
    wide = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-zero-retry-k32-reg")
    assert wide["imagine"].pop("k1") == PAPER_K1 == 4 * retry["imagine"].pop("k1")
    assert wide["filter"]["k2"] == PROFILES["main"]["k2"]
    wide["name"] = retry["name"]
    assert wide == retry


def test_the_narrow_pair_row_is_the_narrow_row_with_a_two_frame_idvm_and_nothing_else():
    """demo-fail-narrow-retry-pair: demo-fail-narrow-retry's recipe and loop (the narrow spread, sim:retry,
    the IDVM's labels) with ``frames: 2`` for U, the one change; the plain narrow row keeps one frame."""
    from bench_policy import PROFILES, _loop_classes, recipe_for

    narrow = recipe_for("insert_grip_hold", 3, PROFILES["main"], threads=1, row="demo-fail-narrow-retry-reg")
    pair = recipe_for("insert_grip_hold", 3, PROFILES["main"], threads=1, row="demo-fail-narrow-retry-pair-reg")
    assert pair["backends"]["value"]["train"].pop("frames") == 2
    assert "frames" not in narrow["backends"]["value"]["train"]
    pair["name"] = narrow["name"]
    assert pair == narrow
    classes = _loop_classes()
    assert classes["demo-fail-narrow-retry-pair"] is classes["demo-fail-narrow-retry"]


def test_the_idvm2_row_holds_narrows_recipe_and_labels_segments_with_its_second_idvm(tmp_path):
    """demo-fail-narrow-retry-idvm2: the narrow row's recipe and anchors; imagined segments take
    their actions from the second (two-frame) IDVM and their progress from U."""
    import numpy as np
    from bench_policy import LABEL_IDVM, PROFILES, SplitLabels, _loop_classes, recipe_for

    from tacodata.backends.idvm import IDVMProgress
    from tacodata.models.idvm import IDVM, IDVMConfig, save_checkpoint
    from tacodata.stages.imagine import SegmentInput

    narrow = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="demo-fail-narrow-retry-reg")
    split = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="demo-fail-narrow-retry-idvm2-reg")
    split["name"] = narrow["name"]
    assert split == narrow and LABEL_IDVM["frames"] == 2
    classes = _loop_classes()
    cls = classes["demo-fail-narrow-retry-idvm2"]
    assert issubclass(cls, classes["demo-fail-narrow-retry"]) and cls.retry is True

    import torch

    def tiny(frames, seed):
        torch.manual_seed(seed)
        cfg = IDVMConfig(frames=frames, cnn_width=32, decoder_width=32, visual_dim=16, tactile_hidden=8,
                         tactile_dim=8, action_hidden=16, progress_hidden=8, image_size=16)
        return IDVMProgress(str(save_checkpoint(IDVM(cfg), tmp_path / f"f{frames}")))

    u, labels = tiny(1, 0), tiny(2, 1)
    rng = np.random.default_rng(0)
    seg = SegmentInput(rng.integers(0, 255, (5, 16, 16, 3), dtype=np.uint8),
                       rng.normal(size=(5, 12)).astype(np.float32), None, 10)
    a, p = SplitLabels(u, labels).predict(seg)
    a_u, p_u = u.predict(seg)
    a_l, _ = labels.predict(seg)
    assert np.array_equal(a, a_l) and np.array_equal(p, p_u) and not np.allclose(a, a_u)


def test_the_nocorr_row_is_demo_fail_zero_whose_filter_keeps_nothing():
    """demo-fail-nocorr: demo-fail-zero's recipe; its loop's filter step keeps no candidate (the
    loop's own NothingKept path: D_train(k) without corrections), every other step the loop's."""
    import pytest
    from bench_policy import PROFILES, _loop_classes, recipe_for

    from tacodata.errors import NothingKept

    plain = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row="demo-fail-zero-reg")
    none = recipe_for("insert_grip_hold", 1, PROFILES["main"], threads=1, row="demo-fail-nocorr-reg")
    none["name"] = plain["name"]
    assert none == plain
    loop = object.__new__(_loop_classes()["demo-fail-nocorr"])
    with pytest.raises(NothingKept):
        loop._step("filter", None, lambda p: 1 / 0)


def test_the_x4_row_is_the_nocorr_row_with_four_times_the_rollouts():
    """demo-fail-nocorr-x4: the no-correction row's recipe with MORE_ROLLOUTS times the rollouts per
    iteration and nothing else; its loop keeps no candidate either."""
    import pytest
    from bench_policy import MORE_ROLLOUTS, PROFILES, _loop_classes, recipe_for

    from tacodata.errors import NothingKept

    plain = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-nocorr-reg")
    more = recipe_for("insert_grip_hold", 2, PROFILES["main"], threads=1, row="demo-fail-nocorr-x4-reg")
    assert MORE_ROLLOUTS > 1
    assert more["data"]["sim"]["rollouts"] == MORE_ROLLOUTS * plain["data"]["sim"]["rollouts"]
    more["data"]["sim"]["rollouts"], more["name"] = plain["data"]["sim"]["rollouts"], plain["name"]
    assert more == plain
    loop = object.__new__(_loop_classes()["demo-fail-nocorr-x4"])
    with pytest.raises(NothingKept):
        loop._step("filter", None, lambda p: 1 / 0)


@pytest.mark.parametrize("row, options", [("demo-fail-nocorr-d08", {"tactile_dropout": 0.8}),
                                          ("demo-fail-nocorr-c1", {"contact_action_steps": 1}),
                                          ("rft-c1", {"contact_action_steps": 1})])
def test_the_own_pi0_rows_change_only_their_warm_start_options(row, options):
    """demo-fail-nocorr-d08 and -c1 (and rft-c1): the no-correction (RFT) row's recipe with π₀'s
    warm-start options alone changed (their -reg keeps them in post-training, as -reg keeps π₀'s),
    the loop the no-correction one."""
    import pytest
    from bench_policy import PI0_OPTIONS, PI0_RFT_ROWS, PROFILES, _loop_classes, recipe_for, tactile_regularisation

    from tacodata.errors import NothingKept

    assert PI0_OPTIONS[PI0_RFT_ROWS.get(row, row)] == options
    assert PI0_OPTIONS["demo-fail-nocorr-d08"]["tactile_dropout"] != tactile_regularisation()["tactile_dropout"]
    for sfx in ("", "-reg"):
        plain_row = "rft" if row in PI0_RFT_ROWS else "demo-fail-nocorr"
        plain = recipe_for("insert_grip_hold", 3, PROFILES["main"], threads=1, row=plain_row + sfx)
        own = recipe_for("insert_grip_hold", 3, PROFILES["main"], threads=1, row=row + sfx)
        assert own["policy"].pop("warm_start_options") == options
        if sfx:
            assert own["policy"]["train"]["options"] == {**tactile_regularisation(), **options}
            own["policy"]["train"]["options"] = plain["policy"]["train"]["options"]
        own["name"] = plain["name"]
        assert own == plain
    loop = object.__new__(_loop_classes()["demo-fail-nocorr"])
    with pytest.raises(NothingKept):
        loop._step("filter", None, lambda p: 1 / 0)


def test_the_d08_rows_share_one_pi0_and_a_draw_links_draw_0s(tmp_path, monkeypatch):
    """The bench's links for the rows with their own π₀ (the loops stood in by a recorder: what is
    checked is which directory each row takes its π₀ and iteration 1 from). The first of
    demo-fail-nocorr-d08[-reg] makes π₀, the second links it; a --draw 1 links its row's draw 0;
    rft-c1 links demo-fail-nocorr-c1's π₀ and iteration-1 rollouts once they exist."""
    import bench_policy as bp

    made = {}

    class Recorder:
        def __init__(self, recipe, out, *, links=(), log=None, **kw):
            self.out, self.links = Path(out), dict(links)

        def run(self):
            made[self.out.name] = self.links
            self.out.mkdir(parents=True, exist_ok=True)
            if "base/policy" not in self.links:       # its own π₀ and iteration 1, as the loop makes them
                (self.out / "base" / "policy").mkdir(parents=True, exist_ok=True)
                (self.out / "base" / "eval.json").write_text("{}")
                (self.out / "iter-1" / "source").mkdir(parents=True, exist_ok=True)
            (self.out / "summary.json").write_text("{}")

    class Classes(dict):
        def __missing__(self, key):
            return Recorder

    monkeypatch.setattr(bp, "_loop_classes", Classes)
    monkeypatch.setattr(bp, "diagnose", lambda d, task: [])
    prof, base = bp.PROFILES["quick"], tmp_path / "insert_grip_hold" / "seed-0"

    def rows(*names, draw=0):
        return bp.run_task_seed("insert_grip_hold", 0, prof, tmp_path, list(names), 1, lambda m: None, draw=draw)

    rows("demo-fail-nocorr-d08-reg")
    assert "base/policy" not in made["demo-fail-nocorr-d08-reg"]
    assert made["demo-fail-nocorr-d08-reg"]["base/idvm"] == base / "taco-sim" / "base/idvm"
    rows("demo-fail-nocorr-d08")
    for part in ("base/policy", "base/eval.json", "iter-1/source", "iter-1/candidates"):
        assert made["demo-fail-nocorr-d08"][part] == base / "demo-fail-nocorr-d08-reg" / part
    assert "iter-1/labelled" not in made["demo-fail-nocorr-d08"]     # its labels and D_train are its own
    rows("demo-fail-nocorr-d08", draw=1)
    draw1 = made["demo-fail-nocorr-d08.draw1"]
    assert draw1["base/policy"] == base / "demo-fail-nocorr-d08" / "base/policy"
    assert draw1["iter-1/anchored"] == base / "demo-fail-nocorr-d08" / "iter-1/anchored"
    assert not (base / "demo-fail-nocorr-d08.draw1" / "base" / "policy").exists()
    # rft-c1: its own π₀ until demo-fail-nocorr-c1[-reg] has made one, then that π₀ and its rollouts
    rows("rft-c1-reg")
    assert "base/policy" not in made["rft-c1-reg"] and "iter-1/source" not in made["rft-c1-reg"]
    rows("demo-fail-nocorr-c1-reg")
    rows("rft-c1")
    for part in ("base/policy", "base/eval.json", "iter-1/source"):
        assert made["rft-c1"][part] == base / "demo-fail-nocorr-c1-reg" / part


def test_the_vision_counterpart_of_the_nocorr_row_is_vision_demo_fail_zero_keeping_nothing():
    """vision-demo-fail-nocorr: vision-demo-fail-zero's recipe (no tactile anywhere, the failures
    labelled 0 from the demos on), its loop the no-correction one."""
    import pytest
    from bench_policy import PROFILES, _loop_classes, recipe_for

    from tacodata.errors import NothingKept

    zero = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="vision-demo-fail-zero")
    none = recipe_for("insert_grip_hold", 0, PROFILES["main"], threads=1, row="vision-demo-fail-nocorr")
    assert none["policy"]["train"]["use_tactile"] is False
    none["name"] = zero["name"]
    assert none == zero
    loop = object.__new__(_loop_classes()["vision-demo-fail-nocorr"])
    with pytest.raises(NothingKept):
        loop._step("filter", None, lambda p: 1 / 0)


def test_probe_options_keep_whole_numbers_ints():
    """policy_probe.py's ``--option K=V``: a whole number is an int (TacoConfig's int fields, e.g.
    augment_shift; session 35's contact_action_steps given as 1.0 was refused by config.json's
    decoder at load), a decimal a float, true/false booleans."""
    from policy_probe import _options

    opts = _options(["augment_shift=0", "contact_action_steps=1", "tactile_noise=0.3", "use_time=true",
                     "freeze_trunk=False", "tactile_dropout=1e-1"])
    assert opts == {"augment_shift": 0, "contact_action_steps": 1, "tactile_noise": 0.3, "use_time": True,
                    "freeze_trunk": False, "tactile_dropout": 0.1}
    assert type(opts["augment_shift"]) is int and type(opts["tactile_noise"]) is float

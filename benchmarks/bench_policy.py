"""Table 1 and Table 2 in simulation (issue 16 item 5): the CFG-RL policy after two TACO
iterations against the base policy, RFT, a DreamGen-like baseline and vision-only TACO.

    uv run python benchmarks/bench_policy.py --quick                    # <= 10 min on 2 cores
    uv run python benchmarks/bench_policy.py --tasks insert_grip_hold --seeds 0   # one piece of the main rows
    uv run python benchmarks/bench_policy.py --ablations --tasks wipe_whiteboard_narrow --seeds 0

The default tasks are ``wipe_whiteboard_narrow`` and ``insert_grip_hold`` (:data:`DEFAULT_TASKS`; until
session 34 ``wipe_whiteboard_servo``, whose π₀ leaves less than the goal's 0.30 of task score to gain)
and the main profile's annotated set has 48 scripted episodes; commands of sessions 1-19 in
RESULTS-policy.md ran with 12 and reproduce with ``--annotated 12``.

Every row is ``tacodata.loop.Loop`` run from the task's recipe (``recipes/<task>_sim.yaml``) with a
``policy`` section, one output directory per task / seed / row under ``--out``, so a rerun
resumes and finished work is reused. Rows of one (task, seed) share what is identical between
them through symlinks (the annotated set, U₀, π₀ and its iteration-1 rollouts), never recompute it.

Rows (``seed s`` = simulated data seed s and policy/IDVM training seed s; every row is evaluated
on the same held-out scenes, ``evaluate(seed=0)``, scene seeds >= 2**32 that no training set uses):

- ``base``: π₀, warm-started on the demonstrations (Algorithm 1's first line).
- ``rft``: RFT. π_k is trained supervised on the demos plus the successful rollouts of iterations
  1..k, from π_{k-1} (image trunk frozen, as every post-training row), with y = 1 on every frame:
  π₀ is trained with the label (y = 1, dropout to the null label), and post-training it with
  ``use_advantage`` off took that conditioning away and lowered it (seed 2: 0.375 → 0.23 in BC
  mode, 0.375 with y = 1; RESULTS-policy.md, session 7). π_{k-1} collects iteration k's rollouts.
- ``dreamgen``: DreamGen-like. From the initial state (frame 0) of every rollout of iteration k,
  the ``sim`` generator imagines whole episodes (``dg_k1`` per state, horizon = episode length - 1:
  the simulator replaying the scripted expert with seeded offsets, which is what our generator can
  do from an initial state), a vision-only IDVM (``use_tactile`` false) labels their actions and
  progress, the filter keeps the top ``dg_k2`` per state by predicted progress gain with FR3
  kinematics but no tactile check; π_k = supervised on demos + the kept imagined episodes of
  iterations 1..k with y = 1 on every frame (as RFT: π₀'s label conditioning kept). Its policy has
  the same inputs as π₀ (tactile included).
- ``vision``: vision-only TACO. The IDVM trained with ``use_tactile`` false, the filter with no
  tactile check (every tactile bound open), and the policy (π₀ included) without tactile.
- ``taco-sim`` / ``taco-vtdit``: TACO iteration 1 and 2, the ``sim`` and the ``vtdit`` generator.
- ablations (``--ablations``, on the ``sim`` generator): ``nofilter`` (every tactile bound open, no
  workspace box, no gain ranking: k2 = k1, tau_p = -inf; the FR3 IK check stays because filter
  derives the joint state from it), ``commanded`` (corrections carry the simulator's commanded
  actions ``action.commanded`` instead of the IDVM's), ``pair`` (TACO with the two-frame IDVM,
  U(I_t, I_t+1, F_t, F_t+1): its own U₀, anchors and labels from π₀'s rollouts), ``demo-start``
  (TACO with ``d_train.start: demos``: D_train(0) is the demos alone, Algorithm 1's line 2, not
  the whole annotated set; iteration 1's curation is taco-sim's), ``fail-zero`` (TACO with
  ``label.before_onset: 0``: y = 0 on every frame of a failed rollout, not only from t* on;
  iteration 1's curation is taco-sim's; ``demo-fail-zero``: the same with ``d_train.start: demos``;
  ``demo-fail-commanded``: ``demo-fail-zero`` with the commanded row's corrections, exact actions,
  from taco-sim's anchors), ``clean`` (a diagnostic: the commanded row with the sim generator's
  offset std 1 mm and no per-frame noise; ``clean-retry``: the same with ``sim:retry``),
  ``taco-retry`` and ``commanded-retry`` (TACO (sim) and the commanded row with ``sim:retry``, the
  generator's default spread), ``aim`` and ``aim-commanded`` (TACO (sim) and the commanded row
  with ``sim:aim``: the sim generator aims a correction's grasp at the object, with no offset
  before the close and a re-approach from the arm's height), ``notac`` (TACO data, policy without
  tactile), and ``w`` (TACO's final π₂ evaluated at w in {1, 1.5, 2, 3}: inference only, the
  policies and the rollouts are those of ``taco-sim``, trained at the recipe's w), and ``oracle``
  (a diagnostic, not a method: TACO (sim) with t* at the simulator's true failure onset, from the
  evaluation-only ``eval_failure_onset``; it measures what the value model's anchors cost).
  ``rft-reg``, ``taco-sim-reg``, ``demo-start-reg``, ``demo-fail-zero-reg``: those rows with π₀'s tactile dropout
  and noise (``TacoConfig``'s defaults) kept in post-training, through ``policy.train.options``,
  where the loop otherwise sees the tactile channel whole after the warm start; each shares its
  row's π₀ and iteration-1 data (RESULTS-policy.md, sessions 24–25). ``demo-start-reg`` is
  Algorithm 1's D_train and labels to the letter with that training option.
  ``demo-fail-zero-retry`` (and ``-reg``): ``demo-fail-zero`` with its own iteration-1 curation from
  taco-sim's anchors by ``sim:retry`` (from a jam the expert lifts back over the hole and descends
  again): corrections that recover from the jams the best row still fails by (session 28).
  ``demo-fail-clean-retry`` (and ``-reg``), a diagnostic: the same with the ``clean-retry`` row's
  corrections (the generator's offset std 1 mm, no per-frame noise, the simulator's commanded
  actions): what near-exact jam recoveries would give the best row. Its two halves:
  ``demo-fail-narrow-retry`` (and ``-reg``; the clean-retry spread, the IDVM's action labels) and
  ``demo-fail-commanded-retry`` (and ``-reg``; ``sim:retry`` at the generator's default spread, the
  commanded actions) say which of the spread and the labels is the lever (session 29).
  ``demo-fail-zero-retry-k32`` (and ``-reg``): ``demo-fail-zero-retry`` with Algorithm 1's K1 = 32
  candidates per anchor instead of the profile's 8, K2 unchanged: the filter's ranking picks its
  K2 from four times as many (session 29).
  ``demo-fail-narrow-retry-pair`` (and ``-reg``): ``demo-fail-narrow-retry`` with the two-frame IDVM
  (``frames: 2``, as the ``pair`` row): its own U₀, anchors and action labels; does a labelling model
  that sees the motion close the narrow row's gap to the clean one (session 30).
  ``demo-fail-narrow-retry-idvm2`` (and ``-reg``), a diagnostic: the narrow row with its anchors and
  U's progress held (taco-sim's), its corrections labelled by a second IDVM trained for the actions
  (``LABEL_IDVM``): what a smaller learned label error buys (session 30).
  ``demo-fail-narrow-retry-a0`` (and ``-reg``), a diagnostic: the narrow row's kept corrections with
  the anchor frame's action label (the failure state each starts from) commanded, frames 1..H the
  IDVM's: whether that one label is what the IDVM gets wrong that matters (session 30).
  ``demo-fail-nocorr`` (and ``-reg``): ``demo-fail-zero`` with no correction kept, D_train(k) the demos
  and the labelled rollouts alone: what the corrections add to the failures labelled 0 (session 30).
  ``demo-fail-nocorr-x4`` (and ``-reg``): the same loop deploying four times the profile's rollouts per
  iteration (its own, from taco-sim's π₀, with taco-sim's U₀): whether more of the policy's own
  labelled rollouts lift it further (session 32). Its ``--draw K`` deploys iteration 1 again rather
  than linking draw 0's.
  ``vision-demo-fail-nocorr``: the vision row's π₀, U₀, rollouts and anchors with ``demo-fail-nocorr``'s
  D_train and labels: the vision-only counterpart of the no-correction row (session 32).
  ``demo-fail-nocorr-d08`` (and ``-reg``, which keeps 0.8 in post-training): the no-correction loop from
  its own tactile π₀, warm-started with tactile dropout 0.8 instead of 0.5 (its ``PI0_OPTIONS``), U₀
  taco-sim's: whether the loop lifts the better tactile π₀ the probe found (session 33). Its
  ``--draw K`` links draw 0's π₀, rollouts and anchors (and makes draw 0 first if it is missing);
  the row and its ``-reg`` share one π₀ and iteration 1 (whichever is made second links the other's).
  ``demo-fail-nocorr-c1`` (and ``-reg``): the same construction with ``contact_action_steps`` 1 as its
  π₀'s option (training as taco-sim's π₀; its PI0_OPTIONS): every policy of the loop re-plans the chunk
  after each action while the fingertips press, so the rollouts the loop deploys, its evaluations and
  π₁, π₂ all do (session 35; the probe's --contact-steps 1 measured it at inference only, session 34).
  ``rft-c1`` (and ``-reg``): RFT from that row's π₀ (linked with its iteration-1 rollouts when made,
  else its own with the same option), so the RFT baseline re-plans in contact too.
  ``vision-demo-fail-zero``: the vision row's π₀, U₀ and iteration-1 curation (no tactile anywhere)
  with ``demo-fail-zero``'s D_train(0) and labels: the vision-only counterpart of that row.

``--draw K`` (K >= 1) trains the requested rows' post-trained policies (π_k, k >= 1) again with seed
S + 100·K into ``ROW.drawK``, on the π₀ and iteration-1 curation the row links (taco-sim's, or
vision's for the vision rows): another training draw of the same row, so a row's lift can be told
from one lucky draw (one moves a row by up to 0.19, RESULTS-policy.md, session 21). The rows that
train π₀ themselves (taco-sim, vision) and the inference-only ``w`` are refused.

``--guidance W`` trains every policy of the run with w = W in its config (default train_policy's
1.5): the weight each π_k is deployed at to collect iteration k+1's rollouts and evaluated at.
Training itself does not read w, so the weights are those of a run at 1.5; only the rollouts
(and so iteration 2's data) and the evaluations change. A π₀ a row links from another output
directory keeps the w it was trained with. A later command on the same ``--out`` (the w row
included) takes the same ``--guidance``, ``--steps`` and sizes: the rows' recipe check refuses a
changed recipe with one error line.

Output: ``OUT/results.json`` (every row, seed and iteration, with the base policy's failure
breakdown and TACO's diagnostics: anchors against the simulator's true onsets, the filter's
rejections, IDVM action error against the commanded actions, imagined/real frames) and the
markdown table on stdout and in ``OUT/table.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TASKS = ("wipe_whiteboard", "insert")
# What the bench runs unless --tasks says otherwise: the variants whose base policy fails by contact
# (issue 16 item 4; benchmarks/RESULTS-policy.md, sessions 9 and 18). Until session 22 the default was
# TASKS themselves, whose base policies do not (wipe_whiteboard fails off the mark, insert never grasps).
DEFAULT_TASKS = ("wipe_whiteboard_narrow", "insert_grip_hold")
# A variant task (any other registered simulator task, e.g. wipe_whiteboard_spring: the board of hidden
# stiffness, issue 16 item 4; docs/sim.md) runs its original's recipe with data.sim.task set.


def recipe_task(task: str) -> str | None:
    """The task whose ``recipes/<task>_sim.yaml`` a (variant) task runs; None for a name that is
    not a registered simulator task with one."""
    from tacodata.sim.tasks import REGISTRY

    if task not in REGISTRY:
        return None
    return next((t for t in TASKS if task == t or task.startswith(t + "_")), None)
ITERATIONS = 2  # Table 1's two TACO iterations per row (--iterations changes it)
ONLY_ROWS = ("base",)  # π₀ alone (the taco-sim row's base/), e.g. to measure the base policy
MAIN_ROWS = ("taco-sim", "taco-vtdit", "rft", "vision", "dreamgen")
ABLATION_ROWS = ("nofilter", "commanded", "pair", "demo-start", "fail-zero", "demo-fail-zero",
                 "demo-fail-zero-reg", "demo-fail-zero-retry", "demo-fail-zero-retry-reg",
                 "demo-fail-clean-retry", "demo-fail-clean-retry-reg", "demo-fail-narrow-retry",
                 "demo-fail-narrow-retry-reg", "demo-fail-commanded-retry", "demo-fail-commanded-retry-reg",
                 "demo-fail-zero-retry-k32", "demo-fail-zero-retry-k32-reg",
                 "demo-fail-narrow-retry-pair", "demo-fail-narrow-retry-pair-reg",
                 "demo-fail-narrow-retry-idvm2", "demo-fail-narrow-retry-idvm2-reg",
                 "demo-fail-narrow-retry-a0", "demo-fail-narrow-retry-a0-reg",
                 "demo-fail-nocorr", "demo-fail-nocorr-reg", "demo-fail-nocorr-x4", "demo-fail-nocorr-x4-reg",
                 "demo-fail-nocorr-d08", "demo-fail-nocorr-d08-reg", "demo-fail-nocorr-c1", "demo-fail-nocorr-c1-reg",
                 "vision-demo-fail-nocorr",
                 "rft-reg", "rft-c1", "rft-c1-reg", "taco-sim-reg", "demo-start-reg", "demo-fail-commanded", "notac",
                 "w",
                 "oracle", "vision-demo-fail-zero",
                 "zoffset", "retry", "clean", "clean-retry", "taco-retry", "commanded-retry", "aim", "aim-commanded")
# rows that label every frame of a failed rollout 0 (label.before_onset), and rows whose D_train(0) is the demos;
# the demo-fail rows (demo-fail-zero and its variants, with the vision counterpart) are both
DEMO_FAIL_ROWS = ("demo-fail-zero", "demo-fail-commanded", "vision-demo-fail-zero", "demo-fail-zero-retry",
                  "demo-fail-clean-retry", "demo-fail-narrow-retry", "demo-fail-commanded-retry",
                  "demo-fail-zero-retry-k32", "demo-fail-narrow-retry-pair", "demo-fail-narrow-retry-idvm2",
                  "demo-fail-narrow-retry-a0", "demo-fail-nocorr", "demo-fail-nocorr-x4", "demo-fail-nocorr-d08",
                  "demo-fail-nocorr-c1", "vision-demo-fail-nocorr")
FAIL_ZERO_ROWS = ("fail-zero", *DEMO_FAIL_ROWS)
DEMO_START_ROWS = ("rft", "rft-c1", "dreamgen", "demo-start", *DEMO_FAIL_ROWS)
# rows that imagine Algorithm 1's K1 = 32 candidates per anchor (the profile's K2 kept): the filter's
# ranking chooses its K2 from four times as many (RESULTS-policy.md, session 29)
PAPER_K1 = 32
PAPER_K1_ROWS = ("demo-fail-zero-retry-k32",)
# rows whose IDVM sees two frames, U(I_t, I_t+1, F_t, F_t+1) (docs/contract.md §10.4): their own U₀,
# anchors and action labels from iteration 1 on
PAIR_ROWS = ("pair", "demo-fail-narrow-retry-pair")
# the demo-fail-narrow-retry-idvm2 rows' labelling IDVM (TrainOptions): the probe's best on the narrow
# row's corrections (policy_probe.py idvm-size; RESULTS-policy.md, session 30)
LABEL_IDVM = {"frames": 2, "steps": 1200, "val_fraction": 0.0}
# rows without tactile: IDVM, filter and policy (π₀ included)
VISION_ROWS = ("vision", "vision-demo-fail-zero", "vision-demo-fail-nocorr")
# rows that deploy MORE_ROLLOUTS times the profile's rollouts per iteration (their own iteration-1 rollouts
# from the linked π₀): does more of the policy's own labelled data lift the no-correction row (session 32)
MORE_ROLLOUTS = 4
MORE_ROLLOUT_ROWS = ("demo-fail-nocorr-x4",)
# rows with their own π₀, warm-started with their PI0_OPTIONS (policy.warm_start_options; their -reg keeps these in
# post-training, as -reg keeps π₀'s): tactile dropout 0.8 lifts the tactile π₀ on insert (policy_probe.py base,
# session 32). A --draw K of them links draw 0's π₀ and iteration 1 (made first if missing).
# Contact re-planning (contact_action_steps 1: a fresh chunk every action while the fingertips press) is an
# inference option: that row's π₀ trains as taco-sim's (the same seed and data), and its rollouts, evaluations and
# post-trained policies re-plan in contact (session 35).
PI0_OPTIONS = {"demo-fail-nocorr-d08": {"tactile_dropout": 0.8}, "demo-fail-nocorr-c1": {"contact_action_steps": 1}}
PI0_ROWS = tuple(PI0_OPTIONS)
# RFT rows whose π₀ is a PI0_ROWS row's (its options; linked, with its iteration-1 rollouts, when that row has
# made them): RFT re-planning in contact, the fair baseline of demo-fail-nocorr-c1
PI0_RFT_ROWS = {"rft-c1": "demo-fail-nocorr-c1"}
# --draw K: ROW.drawK is ROW with its post-trained policies (π_k, k >= 1) trained with seed S + DRAW_SEED_STEP·K;
# π₀, the annotated set, U₀ and iteration 1's curation are draw 0's (linked). Rows that make their own π₀ have none.
DRAW_SEED_STEP = 100
DRAW = ".draw"


def draw_dir(row: str, draw: int) -> str:
    """The directory (and results key) of ``row``'s training draw ``draw``: ``row`` itself for 0."""
    return f"{row}{DRAW}{draw}" if draw else row


def split_draw(name: str) -> tuple[str, int]:
    """(row, draw) of a row directory or results key (:func:`draw_dir` inverted)."""
    row, _, k = name.partition(DRAW)
    return row, int(k or 0)


NO_DRAW_ROWS = ("base", "taco-sim", "vision", "w")
# ROW + REG: ROW whose post-training keeps π₀'s tactile dropout and noise (TacoConfig's defaults)
# instead of training.POST_TACTILE_DROPOUT / POST_TACTILE_NOISE (0: the channel whole)
REG = "-reg"
# the zoffset row's sim generator offset std (m, x / y / z): the default is 6 mm on every axis
ZOFFSET_STD = (0.006, 0.006, 0.0015)
# the clean row's sim generator: offset std and per-frame action noise std (m); default 6 and 1.5 mm
CLEAN_SPREAD = (0.001, 0.0)
W_GRID = (1.0, 1.5, 2.0, 3.0)
# how the bench's own sim generators (the zoffset, retry, clean and narrow rows' spread) are recorded in
# the imagine lineage; policy_probe.py rebuilds them from it (described_sim)
DESCRIBED_SIM = re.compile(r"sim \((?P<retry>retry, )?offset std (?P<offset>\([^)]*\)|[-+0-9.e]+) m"
                           r"(?:, noise std (?P<noise>[-+0-9.e]+) m)?\)")


def described_generator(offset, noise=None, *, retry: bool):
    """(description, SimGenerator) of a bench loop's sim generator with offset std ``offset`` (m, a
    number or per axis) and per-frame noise std ``noise`` (None: the generator's default)."""
    import numpy as np

    from tacodata.backends.sim import SimGenerator

    noise_text = "" if noise is None else f", noise std {noise} m"
    text = f"sim ({'retry, ' if retry else ''}offset std {offset} m{noise_text})"
    std = np.array(offset) if isinstance(offset, tuple) else offset
    return text, SimGenerator(offset_std=std, retry=retry, **({} if noise is None else {"noise_std": noise}))


class SplitLabels:
    """U's progress everywhere, and for imagined segments the actions of another model: a second
    IDVM (``labels``), or with ``labels`` None no actions, so imagine takes the generator's
    commanded ones (``action.commanded``). The corrections' action labels change while the
    anchors and the filter's ranking stay U's."""

    def __init__(self, inner, labels=None):
        self.inner, self.labels = inner, labels
        self.name = f"{inner.name}+commanded" if labels is None else f"{inner.name}+actions:{labels.name}"

    def predict(self, episode):
        a, p = self.inner.predict(episode)
        if type(episode).__name__ == "SegmentInput":
            a = None if self.labels is None else self.labels.predict(episode)[0]
        return a, p

    def __getattr__(self, k):
        return getattr(self.inner, k)


def described_sim(text: str):
    """The SimGenerator a :func:`described_generator` description stands for; None for any other text."""
    import numpy as np

    m = DESCRIBED_SIM.fullmatch(text)
    if m is None:
        return None
    offset = np.array(m["offset"].strip("()").split(","), dtype=float)
    noise = None if m["noise"] is None else float(m["noise"])
    return described_generator(tuple(offset.tolist()) if offset.size > 1 else float(offset[0]), noise,
                               retry=bool(m["retry"]))[1]
W_FIELDS = ("success_rate", "wilson95", "task_score", "episodes", "classes")  # of each w grid evaluation kept


def w_key(row_dir: str) -> str:
    """The results key of the w grid over ``row_dir``'s π₂ (``--w-of``): "w" for taco-sim's, as before."""
    return "w" if row_dir == "taco-sim" else f"w:{row_dir}"


def is_w_key(key: str) -> bool:
    """A results key of a w grid (:func:`w_key`), not of a row."""
    return key == "w" or key.startswith("w:")


# the order of the table's post-trained rows (w is a grid over taco-sim's π₂, tabled apart)
TABLE_ROWS = ("rft", "dreamgen", "vision", "taco-sim", "taco-vtdit") + tuple(r for r in ABLATION_ROWS if r != "w")

PROFILES = {
    # tiny everything: the pipeline end to end, numbers meaningless (10 episodes per row)
    "quick": {
        "seeds": [0],
        "episodes": 10,
        "demos": 4,
        "annotated": 6,
        "rollouts": 6,
        "size": 64,
        "warm_steps": 120,
        "steps": 60,
        "batch_size": 32,
        "idvm_steps": 60,
        "vtdit": {"steps": 20, "ae_steps": 20, "batch_size": 4, "threads": 1},
        "k1": 4,
        "horizon": 8,
        "max_anchors": 2,
        "k2": 2,
        "dg_k1": 2,
        "dg_k2": 1,
    },
    # the main rows: >= 200 held-out episodes, 2 training seeds
    "main": {
        "seeds": [0, 1],
        "episodes": 200,
        "demos": 6,
        # 48 scripted episodes halve the IDVM's label error against 12 (session 20); sessions 1-19 ran
        # with 12, so their commands reproduce with --annotated 12
        "annotated": 48,
        "rollouts": 16,
        "size": 64,
        "warm_steps": 1500,
        "steps": 800,
        "batch_size": 64,
        "idvm_steps": 300,
        "vtdit": {"steps": 400, "ae_steps": 300, "threads": 1},
        "k1": 8,
        "horizon": 12,
        "max_anchors": 3,
        "k2": 4,
        "dg_k1": 4,
        "dg_k2": 2,
    },
}
OPEN = 1e12  # an open tactile bound


# ---- recipes ----------------------------------------------------------------------------------------------
def recipe_for(task: str, seed: int, prof: dict, *, threads: int, row: str, draw: int = 0) -> dict:
    """The task's recipe with the profile's sizes and a policy section; ``row`` sets what differs,
    ``draw`` the post-training seed (another training draw of π_k, k >= 1)."""
    from tacodata.recipe import load_recipe, merge_recipe

    name, reg = row, row.endswith(REG)
    row = row.removesuffix(REG)
    r = load_recipe(ROOT / "recipes" / f"{recipe_task(task)}_sim.yaml")
    notac = row in (*VISION_ROWS, "notac")
    over = {
        "iterations": prof.get("iterations", ITERATIONS),
        "data": {
            "sim": {
                "task": task,
                "demos": prof["demos"],
                "annotated": prof["annotated"],
                "rollouts": prof["rollouts"] * (MORE_ROLLOUTS if row in MORE_ROLLOUT_ROWS else 1),
                "size": prof["size"],
                "seed": seed,
            }
        },
        "anchor": {"max_anchors": prof["max_anchors"]},
        "imagine": {"k1": PAPER_K1 if row in PAPER_K1_ROWS else prof["k1"], "horizon": prof["horizon"], "seed": seed},
        "filter": {"k2": prof["k2"]},
        "label": {**({"ratio": prof["ratio"]} if prof.get("ratio") else {}),
                  # fail-zero: y = 0 on every frame of a failed rollout, not only from t* on
                  **({"before_onset": 0} if row in FAIL_ZERO_ROWS else {})},
        # RFT and DreamGen train on the demos + their own data; demo-start is TACO from D_demo
        **({"d_train": {"start": "demos"}} if row in DEMO_START_ROWS else {}),
        "backends": {
            "value": {
                "type": "idvm",
                "refit": "none" if row == "dreamgen" else "rollouts",
                "train": {
                    "steps": prof["idvm_steps"],
                    "batch_size": 32,
                    "image_size": 64,
                    "seed": seed,
                    "threads": threads,
                    "use_tactile": row not in (*VISION_ROWS, "dreamgen"),
                    **({"frames": 2} if row in PAIR_ROWS else {}),
                },
            },
            "generator": (
                {"type": "vtdit", "refit": "real", "train": dict(prof["vtdit"])}
                if row == "taco-vtdit"
                # the aim rows: the sim generator aims a correction's grasp (docs/imagine.md)
                else {"type": "sim", "arg": "aim"} if row in ("aim", "aim-commanded")
                # the retry rows: the sim generator's expert re-timed from a jam or a lapse (docs/imagine.md)
                else {"type": "sim", "arg": "retry"} if row in ("taco-retry", "commanded-retry", "demo-fail-zero-retry",
                                                                "demo-fail-commanded-retry", *PAPER_K1_ROWS)
                else {"type": "sim"}
            ),
        },
    }
    r = merge_recipe(r, over)
    if row == "nofilter":
        r["filter"] = {**r["filter"], "k2": prof["k1"], "tau_p": -1e9, "workspace": [-10, 10, -10, 10, -10, 10]}
    pi0_row = PI0_RFT_ROWS.get(row, row)   # the row whose π₀ options this row's π₀ takes
    r["policy"] = {
        "train": {
            "steps": prof["steps"],
            "batch_size": prof["batch_size"],
            "seed": seed + DRAW_SEED_STEP * draw,
            "threads": threads,
            "use_tactile": not notac,
            "use_advantage": True,
            **({"guidance": prof["guidance"]} if prof.get("guidance") is not None else {}),
            **({"options": {**tactile_regularisation(), **PI0_OPTIONS.get(pi0_row, {})}} if reg else {}),
        },
        "warm_start_steps": prof["warm_steps"],
        **({"warm_start_options": dict(PI0_OPTIONS[pi0_row])} if pi0_row in PI0_ROWS else {}),
        "eval": {"episodes": prof["episodes"], "seed": 0},
    }
    r["name"] = f"{task}-{name}-seed{seed}" + (f"-draw{draw}" if draw else "")
    return r


def tactile_regularisation() -> dict:
    """π₀'s tactile dropout and noise (``TacoConfig``'s defaults), as ``policy.train.options``:
    the warm start trains with them anyway, and post-training then keeps them."""
    from tacodata.policy.configuration_taco import TacoConfig

    fields = TacoConfig.__dataclass_fields__
    return {k: fields[k].default for k in ("tactile_dropout", "tactile_noise")}


def open_bounds(bounds: dict) -> dict:
    """Tactile bounds no candidate can fail: the vision-only filter."""
    n = len(bounds["channels"])
    out = {k: v for k, v in bounds.items() if k not in ("max_spike", "max_roughness", "max_repeat")}
    # source stays an object (schemas/bounds.schema.json): what the bounds were calibrated on, marked open
    out.update(min=[-OPEN] * n, max=[OPEN] * n, max_change=[OPEN] * n,
               source={**(bounds.get("source") or {}), "open": "no tactile check"})
    return out


# ---- evaluation with the failure breakdown -----------------------------------------------------------------
def oracle_progress(n: int, onset: int, window: int, eps: float):
    """The ``oracle`` row's progress column for an episode of ``n`` frames, for the anchor rule
    p̂[t+Δ] − p̂[t] < ε (``window`` Δ, ``eps`` ε): rising by r per frame up to the simulator's
    failure ``onset`` (−1: none, rising to the end), then falling by f per frame, so that the
    rule holds from the onset on and nowhere before it. f = (max(0, −ε) + 0.01) / Δ makes Δ
    frames after the onset a drop below ε; r = max(1/n, 2 max(ε, 0), 0.01) keeps every window
    that ends up to Δ − 1 frames past the onset above ε."""
    import numpy as np

    t = np.arange(n, dtype=np.float64)
    rise = max(1.0 / n, 2.0 * max(eps, 0.0), 0.01)
    if onset < 0:
        return (rise * t).astype(np.float32)
    fall = (max(0.0, -eps) + 0.01) / window
    return np.where(t <= onset, rise * t, rise * onset - fall * (t - onset)).astype(np.float32)


def failure_class(task: str, mets: list[dict], ok: bool) -> str:
    """Why an episode failed, from the simulator's per-frame metrics: ``no grasp`` / ``dropped``
    (imitation; but ``dropped at contact``, a contact failure, when the object touched the board or
    the block between the lift and the loss: true of every insert_grip drop session 15 looked
    at), ``missed`` (never reached the contact the task needs: perception/trajectory) or a
    contact failure: the eraser touched the board but left > 10 % of the mark, ``too light`` when
    most contact frames are below the erasing force, ``too hard`` when most are above the
    variant's upper limit (the spring board's 45 N, where the felt streaks), ``under-erased``
    otherwise; ``jammed``: the peg reached the hole's chamfer but did not go in."""
    from tacodata.sim.episodes import lift_frame

    if ok:
        return "success"
    lift = lift_frame(mets)
    if lift is None:
        return "no grasp"
    if not mets[-1]["grasped"]:
        lost = next(t for t in range(lift, len(mets)) if not mets[t]["grasped"])
        # a drop after the object touched the board or the block is how that contact ended
        return "dropped at contact (contact)" if any(m["contact"] for m in mets[lift:lost + 1]) else "dropped"
    from tacodata.sim.tasks import get

    spec = get(task)
    if task.startswith("wipe_whiteboard"):
        f = [m["normal_force"] for m in mets if m["contact"]]
        if not f:
            return "missed the board"
        light = sum(x < spec.wipe_threshold for x in f)
        hard = sum(x >= spec.wipe_threshold and not spec.erases(x) for x in f)
        if hard > len(f) - light - hard:
            return "too hard (contact)"      # the felt streaks (a variant's upper force limit)
        return "too light (contact)" if light > len(f) - light - hard else "under-erased (contact)"
    over = spec.hole_half + spec.chamfer - spec.peg_half[0]
    if min(m["hole_error"] for m in mets) > over:
        return "missed the hole"
    return "jammed (contact)"


def evaluate_breakdown(task: str, policy, *, episodes: int, seed: int, size: int, length) -> dict:
    """``tacodata.sim.deploy.evaluate``'s result (same seeds, same numbers) plus each episode's
    failure class and contact statistics."""
    import numpy as np

    from tacodata.sim.deploy import EVAL_SEED_BASE, _episodes, _policy_name, eval_seeds, wilson
    from tacodata.sim.episodes import task_score
    from tacodata.sim.tasks import get

    spec = get(task)
    seeds = eval_seeds(seed, episodes)
    per = []
    for s, (_, side, mets) in zip(seeds, _episodes(task, policy, seeds, size, length, False, "eval"), strict=True):
        ok = side["outcome"] == "success"
        row = {
            "seed": s,
            "outcome": side["outcome"],
            "task_score": task_score(task, mets),
            "completion_step": int(side["keyframes"][-1]) if ok else None,
            "failure_onset": int(side["failure_onset"]),
            "length": len(mets),
            "class": failure_class(task, mets, ok),
        }
        if task.startswith("wipe_whiteboard"):
            f = [m["normal_force"] for m in mets if m["contact"]]
            row["contact_frames"], row["mean_contact_force"] = len(f), float(np.mean(f)) if f else 0.0
            # frames at or above the erasing force, and of those the ones that erase (a variant's felt
            # streaks above a force limit): many pressing but few erasing = too hard
            row["pressing_frames"] = int(sum(x >= spec.wipe_threshold for x in f))
            row["erasing_frames"] = int(sum(spec.erases(x) for x in f))
            row["erased"] = float(mets[-1]["erased"])
        else:
            row["min_hole_error_mm"] = 1000 * float(min(m["hole_error"] for m in mets))
        per.append(row)
    wins = sum(r["outcome"] == "success" for r in per)
    steps = [r["completion_step"] for r in per if r["completion_step"] is not None]
    classes = {}
    for r in per:
        classes[r["class"]] = classes.get(r["class"], 0) + 1
    return {
        "task": task,
        "episodes": episodes,
        "seed": seed,
        "policy": _policy_name(policy),
        "success_rate": wins / episodes,
        "wilson95": wilson(wins, episodes),
        "task_score": float(np.mean([r["task_score"] for r in per])),
        "completion_steps": float(np.mean(steps)) if steps else None,
        "classes": classes,
        "per_episode": per,
        "seeds": seeds,
        "seed_scheme": f"scene seed = {EVAL_SEED_BASE} + SeedSequence([seed, i]) draw (32 bits)",
    }


def timed_breakdown(recipe: dict, policy_dir, guidance: float | None = None) -> dict:
    """:func:`evaluate_breakdown` of ``policy_dir`` on the recipe's held-out scenes (its
    ``policy.eval`` seed and episodes, its simulator task, size and length), with the wall time."""
    from tacodata.policy import load_sim_policy

    sim, ev = recipe["data"]["sim"], recipe["policy"]["eval"]
    t0 = time.perf_counter()
    doc = evaluate_breakdown(
        sim["task"],
        load_sim_policy(policy_dir, seed=ev["seed"], guidance=guidance),
        episodes=ev["episodes"],
        seed=ev["seed"],
        size=sim["size"],
        length=sim["length"],
    )
    doc["seconds"] = round(time.perf_counter() - t0, 1)
    return doc


# ---- the loops -----------------------------------------------------------------------------------------------
def _loop_classes():

    import tacodata.dataset as td
    from tacodata.loop import Loop

    class BenchLoop(Loop):
        """The loop, with shared paths linked in, a one-process annotated set and the breakdown eval."""

        def __init__(self, recipe, out, *, links=(), open_filter=False, guidance=None, **kw):
            super().__init__(recipe, out, **kw)
            self.links, self.open_filter, self.guidance = dict(links), open_filter, guidance

        def run(self, iterations=None):
            for rel, target in self.links.items():
                p = self.out / rel
                if not p.exists() and Path(target).exists():
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.symlink_to(Path(target).resolve())
            return super().run(iterations)

        def _annotated_source(self):
            data = self.r["data"]
            sim = data["sim"]

            def make(path):
                from tacodata.sim import generate

                return generate(
                    sim["task"],
                    path,
                    demos=sim["demos"],
                    rollouts=sim["annotated"],
                    seed=sim["seed"],
                    size=sim["size"],
                    length=sim["length"],
                    progress=False,
                    workers=1,
                )

            return self._step("source", self.out / "base" / "source", make)

        def prepare(self):
            ann, labelled, bounds = super().prepare()
            return ann, labelled, (open_bounds(bounds) if self.open_filter else bounds)

        def _bounds(self, d, ann, rollouts, base):
            # an open filter stays open: no iteration recalibrates its bounds
            return base if self.open_filter else super()._bounds(d, ann, rollouts, base)

        def _evaluate(self, policy, path):
            from tacodata.dataset import atomic_write_text

            if not path.exists():
                res = timed_breakdown(self.r, policy, guidance=self.guidance)
                atomic_write_text(path, json.dumps(res, indent=2))
                self.log(f"policy eval: {res['seconds']} s → {path} (success {res['success_rate']:.0%})")
            res = json.loads(path.read_text())
            return {
                "policy": str(policy),
                "policy_success": res["success_rate"],
                "policy_wilson95": res["wilson95"],
                "policy_task_score": res["task_score"],
                "policy_eval_episodes": res["episodes"],
            }

    class RFTLoop(BenchLoop):
        """Rejection-sampling fine-tuning: D(k) = demos + successful rollouts 1..k, supervised."""

        def _value_model(self, base, annotated):
            return None, None

        def _generator(self, base, real):
            return None

        def _refit(self, k, d, annotated, anchored, value, generator):
            return value, generator

        def iteration(self, k, src, value, generator, bounds, train_prev):
            d = self.out / f"iter-{k}"
            side = src.episodes_sidecar.to_pylist()
            wins = [r["episode_index"] for r in side if r["outcome"] == "success"]
            train = train_prev
            if wins:
                from tacodata.stages.label import label

                succ = self._step(
                    "successes", d / "successes", lambda p: td.select_episodes(src, wins, p, stage="rft-successes")
                )
                # y = 1 on every frame: π_k keeps π₀'s label conditioning (see the module docstring)
                lab = self._step("label", d / "labelled", lambda p: label(succ, out=p, onsets="annotated"))
                train = self._concat([train_prev, lab], d / "train", "aggregate", carry=("advantage",))
            summary = {
                "iteration": k,
                "rollouts": src.num_episodes,
                "source": str(src.root),
                "rollout_success": round(len(wins) / max(1, len(side)), 4),
                "failed_rollouts": len(side) - len(wins),
                "train_episodes": train.num_episodes,
                "train_frames": train.num_frames,
                "train": str(train.root),
            }
            return None, train, summary

    class DreamGenLoop(BenchLoop):
        """DreamGen-like: whole episodes imagined from the rollouts' initial states, labelled by a
        vision-only IDVM, filtered without tactile; supervised on demos + kept imagined episodes."""

        def __init__(self, recipe, out, *, dg_k1, dg_k2, **kw):
            super().__init__(recipe, out, open_filter=True, **kw)
            self.dg_k1, self.dg_k2 = dg_k1, dg_k2

        def _refit(self, k, d, annotated, anchored, value, generator):
            return value, generator

        def iteration(self, k, src, value, generator, bounds, train_prev):
            import pyarrow as pa

            from tacodata.dataset.sidecar import rows_to_table
            from tacodata.errors import NothingKept
            from tacodata.stages.filter import filter_candidates
            from tacodata.stages.imagine import imagine
            from tacodata.stages.label import label
            from tacodata.stages.progress import progress

            d = self.out / f"iter-{k}"
            spec, model = value
            prog = self._step("progress", d / "progress", lambda p: progress(src, model, out=p, spec=spec))
            side = prog.episodes_sidecar.to_pylist()
            eps = [r["episode_index"] for r in side]
            p0 = [float(prog.column("progress_pred")[prog.episode_slice(e).start]) for e in eps]

            def make_anchors(p):
                for r in side:
                    r["estimated_onset"] = -1
                n = len(eps)
                table = pa.table(
                    {
                        "episode_index": pa.array(eps, pa.int64()),
                        "frame_index": pa.array([0] * n, pa.int64()),
                        "progress_pred": pa.array(p0, pa.float64()),
                        "is_onset": pa.array([False] * n),
                        "window": pa.array([0] * n, pa.int64()),
                        "eps": pa.array([0.0] * n),
                        "column": pa.array(["progress_pred"] * n),
                    }
                )
                return td.with_columns(
                    prog,
                    {},
                    p,
                    stage="anchor",
                    params={"dreamgen": "initial states"},
                    sidecars={"anchors": table, "episodes": rows_to_table(side)},
                )

            anc = self._step("initial states", d / "anchored", make_anchors)
            horizon = int(min(anc.lengths)) - 1
            gspec, gen = generator
            cands = self._step(
                "imagine",
                d / "candidates",
                lambda p: imagine(
                    anc,
                    gen,
                    model,
                    out=p,
                    k1=self.dg_k1,
                    horizon=horizon,
                    seed=self.r["imagine"]["seed"] + k - 1,
                    generator_spec=gspec,
                    model_spec=spec,
                    runner=self._runner,
                ),
            )
            summary = {
                "iteration": k,
                "rollouts": src.num_episodes,
                "source": str(src.root),
                "rollout_success": round(sum(r["outcome"] == "success" for r in side) / max(1, len(side)), 4),
                "anchors": len(eps),
                "candidates": cands.num_episodes,
                "horizon": horizon,
                "kept": 0,
            }
            train = train_prev
            try:
                kept = self._step(
                    "filter",
                    d / "kept",
                    lambda p: filter_candidates(
                        cands, out=p, bounds=bounds, k2=self.dg_k2, tau_p=-1e9, runner=self._runner
                    )[0],
                )
            except NothingKept as exc:
                summary["rejections"] = dict(exc.reasons)
                kept = None
            if kept is not None:
                summary["kept"] = kept.num_episodes
                lab = self._step("label", d / "labelled", lambda p: label(anc, out=p, corrections=kept))
                imag = [r["episode_index"] for r in lab.episodes_sidecar.to_pylist() if r["source"] == "imagined"]
                only = self._step(
                    "imagined", d / "imagined", lambda p: td.select_episodes(lab, imag, p, stage="dreamgen-imagined")
                )
                # y = 1 on every frame (imagined episodes are labelled 1): π_k keeps π₀'s label
                # conditioning, as the RFT row does (module docstring)
                train = self._concat([train_prev, only], d / "train", "aggregate", carry=("advantage",))
            summary.update(train_episodes=train.num_episodes, train_frames=train.num_frames, train=str(train.root))
            return anc, train, summary

    class CommandedLoop(BenchLoop):
        def _value_model(self, base, annotated):
            spec, model = super()._value_model(base, annotated)
            return f"{spec}+commanded", SplitLabels(model)

        def _train_idvm(self, path, data):
            spec, model = super()._train_idvm(path, data)
            return f"{spec}+commanded", SplitLabels(model)

    class OracleAnchorLoop(BenchLoop):
        """Diagnostic: TACO (sim) with t* at the simulator's true onset. The progress column the
        anchor stage reads is replaced by :func:`oracle_progress`: rising up to each failure's
        ``eval_failure_onset`` and falling after it, for the recipe's anchor window Δ and threshold
        ε, so the rule p̂[t+Δ] − p̂[t] < ε puts t* exactly there and the other anchors after it;
        U's own p̂ still ranks the candidates. (Flat after the onset, as it was until session 9,
        suits a stall rule, ε > 0, only: with the wipe recipe's drop rule, ε = −0.3 since
        session 6, it found no anchor at all.)"""

        def _step(self, name, path, make, section=None):
            if name != "progress":
                return super()._step(name, path, make, section)

            def oracle(p):
                import numpy as np

                model = make(p.parent / "progress-model")
                # the merged recipe's rule (its defaults filled in), as Loop reads it
                window, eps = self.r["anchor"]["window"], self.r["anchor"]["eps"]
                col = np.zeros(model.num_frames, dtype=np.float32)
                for r in model.episodes_sidecar.to_pylist():
                    sl = model.episode_slice(r["episode_index"])
                    n = sl.stop - sl.start
                    onset = r.get("eval_failure_onset", -1) if r["outcome"] == "failure" else -1
                    col[sl] = oracle_progress(n, onset, window, eps)
                src = td.open(td.lineage_parent(model))
                added = {k: model.column(k) for k in model.features if k not in src.features}
                added["progress_pred"] = col
                return td.with_columns(src, added, p, stage="progress-oracle", params={"oracle": "eval_failure_onset"})

            return super()._step(name, path, oracle, section)

    class ZOffsetLoop(BenchLoop):
        """Diagnostic: TACO (sim) with the sim generator's z offset at 1.5 mm instead of 6 mm: on the
        spring board (3.5–25 kN/m) 6 mm is 20–150 N against an erasing window of 15–45 N."""

        retry = False

        def _generator(self, base, real):
            return described_generator(ZOFFSET_STD, retry=self.retry)

    class RetryLoop(ZOffsetLoop):
        """Diagnostic: the zoffset row with the sim generator's expert re-timed (``retry``): from an
        anchor past the stroke's approach, with the mark not erased, it goes back above the stroke's
        start and wipes again, instead of finishing its own time-indexed stroke and lifting."""

        retry = True

    class NarrowLoop(BenchLoop):
        """The sim generator's spread nearly removed (offset std 1 mm, no per-frame noise,
        ``CLEAN_SPREAD``), the IDVM's action labels kept: near-expert corrections as the labelling
        model sees them."""

        retry = False

        def _generator(self, base, real):
            return described_generator(*CLEAN_SPREAD, retry=self.retry)

    class NarrowRetryLoop(NarrowLoop):
        """Diagnostic: the narrow spread with the expert re-timed (``sim:retry``) and the IDVM's
        labels: the clean-retry row's corrections without its commanded actions."""

        retry = True

    class LabelIDVMLoop(NarrowRetryLoop):
        """Diagnostic: the narrow row (its anchors, U's progress and ranking, linked from taco-sim)
        whose corrections are labelled by an IDVM trained for the actions (``LABEL_IDVM``: two
        frames, 1200 steps, no held-out selection) on U's own training data each time U is trained:
        what a learned labelling model's smaller error buys with the anchors held fixed."""

        def _label_model(self, path, data):
            from tacodata.backends import resolve
            from tacodata.loop import IDVM_TRAIN_DEFAULTS
            from tacodata.models.train import TrainOptions, train

            opts = {**IDVM_TRAIN_DEFAULTS, **self.r["backends"]["value"].get("train", {}), **LABEL_IDVM}
            self._fit("label idvm train", path, lambda ds, tmp: train(ds, tmp, TrainOptions(**opts)), data)
            return resolve(f"idvm:{path}")

        def _train_idvm(self, path, data):   # U₀ (base/idvm, through _value_model) and each refit
            spec, model = super()._train_idvm(path, data)
            labels = self._label_model(path.parent / "label-idvm", data)
            return f"{spec}+actions:{labels.name}", SplitLabels(model, labels)

    class AnchorCommandedLoop(NarrowRetryLoop):
        """Diagnostic: the narrow row's kept corrections with the anchor frame's action label (frame
        0, the real failure state the correction starts from) set to the simulator's commanded
        action; frames 1..H keep the IDVM's. The filter runs on the IDVM's labels, as the narrow
        row's (``kept-idvm``), so iteration 1's kept corrections are the same ones."""

        def _step(self, name, path, make, section=None):
            if name != "filter":
                return super()._step(name, path, make, section)

            def exact_first(p):
                import numpy as np

                import tacodata.dataset as td
                from tacodata.recipe import INDEX_COLUMNS

                first_try = p.parent / "kept-idvm"   # an interrupted run's is reused, as _step reuses a stage's
                kept = td.open(first_try) if td.is_dataset(first_try) else make(first_try)
                action, first = np.array(kept.column("action")), np.asarray(kept.column("frame_index")) == 0
                action[first] = np.asarray(kept.column("action.commanded"))[first]
                keep = [k for k, f in kept.features.items() if f["dtype"] != "video" and k not in INDEX_COLUMNS]
                return td.concatenate([(kept, {"action": action})], p, stage="filter", keep=keep,
                                      params=dict(kept.lineage["params"]), parents=[kept])

            return super()._step(name, path, exact_first, section)

    class NoCorrectionsLoop(BenchLoop):
        """Ablation: the loop with no correction kept (the filter keeps nothing, as when every
        candidate is rejected): D_train(k) is the demos and the labelled rollouts alone, CFG-RL
        as in the other rows. What the corrections add to the failures labelled 0. (Iteration 2
        still imagines its candidates, to no use: the loop reports their count.)"""

        def _step(self, name, path, make, section=None):
            if name == "filter":
                from tacodata.errors import NothingKept

                raise NothingKept("the no-corrections row keeps no candidate", {"no corrections (ablation)": 0})
            return super()._step(name, path, make, section)

    class CleanLoop(NarrowLoop, CommandedLoop):
        """Diagnostic: the commanded row with the sim generator's spread nearly removed (offset std
        1 mm, no per-frame noise, ``CLEAN_SPREAD``): exact actions on near-expert corrections. It
        asks whether the generator's offsets and noise are what makes exact corrections cost."""

    class CleanRetryLoop(CleanLoop):
        """Diagnostic: the clean row with the expert re-timed (``sim:retry``). On insert_grip a
        correction from past the landmark 2 cm above the hole, with the peg not inserted, goes back
        up over the hole and descends again instead of pressing on from a jam."""

        retry = True

    return {"bench": BenchLoop, "rft": RFTLoop, "dreamgen": DreamGenLoop, "commanded": CommandedLoop,
            "oracle": OracleAnchorLoop, "zoffset": ZOffsetLoop, "retry": RetryLoop, "clean": CleanLoop,
            "clean-retry": CleanRetryLoop, "aim-commanded": CommandedLoop, "commanded-retry": CommandedLoop,
            "demo-fail-commanded": CommandedLoop, "demo-fail-clean-retry": CleanRetryLoop,
            "demo-fail-narrow-retry": NarrowRetryLoop, "demo-fail-commanded-retry": CommandedLoop,
            "demo-fail-narrow-retry-pair": NarrowRetryLoop, "demo-fail-narrow-retry-idvm2": LabelIDVMLoop,
            "demo-fail-narrow-retry-a0": AnchorCommandedLoop, "demo-fail-nocorr": NoCorrectionsLoop,
            "demo-fail-nocorr-x4": NoCorrectionsLoop, "vision-demo-fail-nocorr": NoCorrectionsLoop}


# ---- diagnostics -----------------------------------------------------------------------------------------------
def is_rft(name: str) -> bool:
    """An RFT row (any draw, with or without -reg): no anchors or corrections to diagnose."""
    return split_draw(name)[0].removesuffix(REG) in ("rft", *PI0_RFT_ROWS)


def diagnose(row_dir: Path, task: str) -> list[dict]:
    """Per iteration: anchors against the simulator's true onsets, the filter's rejections, the
    IDVM's action error against the commanded actions, imagined/real frames in D_train."""
    import numpy as np

    import tacodata.dataset as td

    out = []
    for k in (1, 2):
        d = row_dir / f"iter-{k}"
        if not (d / "train").exists():
            continue
        doc = {"iteration": k}
        src = td.open(d / "source")
        truth = {r["episode_index"]: r for r in src.episodes_sidecar.to_pylist()}
        if (d / "anchored").exists():
            anc = td.open(d / "anchored")
            errs, missing, late = [], 0, 0
            for r in anc.episodes_sidecar.to_pylist():
                if r["outcome"] != "failure":
                    continue
                t_true, t_hat = int(truth[r["episode_index"]].get("eval_failure_onset", -1)), int(r["estimated_onset"])
                if t_hat < 0:
                    missing += 1
                elif t_true >= 0:
                    errs.append(t_hat - t_true)
                    late += t_hat > t_true
            e = np.asarray(errs, dtype=float)
            doc["anchors"] = {
                "failures": missing + len(errs),
                "no_anchor": missing,
                "onset_error_mean": float(e.mean()) if len(e) else None,
                "onset_abs_error_mean": float(np.abs(e).mean()) if len(e) else None,
                "within_3_frames": int((np.abs(e) <= 3).sum()),
                "late": int(late),
            }
        if (d / "candidates").exists():
            c = td.open(d / "candidates")
            if "action.commanded" in c.features:
                diff = np.abs(c.column("action") - c.column("action.commanded"))
                doc["idvm_action_mae_candidates"] = {
                    "xyz": float(diff[:, :3].mean()),
                    "rot": float(diff[:, 3:6].mean()),
                    "gripper": float(diff[:, 6].mean()),
                }
                cmd = np.abs(c.column("action.commanded"))
                doc["commanded_action_abs_mean"] = {"xyz": float(cmd[:, :3].mean()), "gripper": float(cmd[:, 6].mean())}
            doc["candidates"] = c.num_episodes
        if (d / "kept").exists():
            kept = td.open(d / "kept")
            if "action.commanded" in kept.features:
                diff = np.abs(kept.column("action") - kept.column("action.commanded"))
                doc["idvm_action_mae_kept"] = {"xyz": float(diff[:, :3].mean()), "gripper": float(diff[:, 6].mean())}
            verdicts = kept.sidecar("verdicts")
            reasons = {}
            if verdicts is not None:
                for r in verdicts.to_pylist():
                    key = "kept" if r["kept"] else (r["reason"].split(":")[0] or "?")
                    reasons[key] = reasons.get(key, 0) + 1
            doc["filter"] = reasons
        train = td.open(d / "train")
        lengths = np.asarray(train.lengths)
        src_kind = train.episodes_sidecar["source"].to_pylist()
        imag = int(sum(n for n, s in zip(lengths, src_kind, strict=True) if s == "imagined"))
        doc["train_frames"] = {
            "real": int(lengths.sum()) - imag,
            "imagined": imag,
            "imagined_per_real": round(imag / max(1, int(lengths.sum()) - imag), 4),
        }
        if "advantage" in train.features:
            doc["label_positive_share"] = round(float(np.mean(train.column("advantage"))), 4)
        out.append(doc)
    return out


# ---- driver ------------------------------------------------------------------------------------------------------
def run_task_seed(
    task: str, seed: int, prof: dict, out: Path, rows: list[str], threads: int, log, save=lambda res: None,
    draw: int = 0, w_of: tuple[str, ...] = ("taco-sim",), w_grid: tuple[float, ...] = W_GRID,
) -> dict:
    """The rows of one (task, seed), in an order that lets each reuse what the rows before it made;
    ``save(res)`` after each row, so an interrupted piece keeps what finished. With ``draw`` K > 0
    the requested rows go to ``ROW.drawK`` (another training draw; the rows they build on stay draw 0's).
    The w row evaluates the π₂ of each row directory in ``w_of`` at every w of ``w_grid``."""
    classes = _loop_classes()
    base = out / task / f"seed-{seed}"
    res: dict = {}

    def go(row, cls="bench", links=(), iterations=None, prerequisite=False, **kw):
        # a prerequisite (taco-sim for the others, draw 0 of a PI0_ROWS row) stays draw 0's
        k = draw if row in want and not prerequisite else 0
        name = draw_dir(row, k)
        d = base / name
        t0 = time.perf_counter()
        recipe = recipe_for(task, seed, prof, threads=threads, row=row, draw=k)
        if iterations is not None:
            recipe["iterations"] = iterations
        loop = classes[cls](
            recipe,
            d,
            links=links,
            log=lambda m: log(f"[{task} s{seed} {name}] {m}"),
            **kw,
        )
        loop.run()
        doc = json.loads((d / "summary.json").read_text())
        doc["seconds"] = round(time.perf_counter() - t0, 1)
        if (d / "base" / "eval.json").exists():
            ev = json.loads((d / "base" / "eval.json").read_text())
            doc["base_breakdown"] = ev.get("classes")
        doc["diagnostics"] = diagnose(d, task) if not is_rft(row) else []
        res[name] = doc
        save(res)
        return d

    ts = base / "taco-sim"
    shared_base = {f"base/{p}": ts / "base" / p for p in ("source", "annotated", "labelled", "bounds.json", "demos")}
    pi0 = {f"base/{p}": ts / "base" / p for p in ("policy", "eval.json")}
    it1 = {"iter-1/source": ts / "iter-1" / "source"}
    want = set(rows)
    if want == {"base"}:  # π₀ alone: the annotated set, the warm start and its evaluation
        go("taco-sim", iterations=0)
        return res
    if want & (set(MAIN_ROWS + ABLATION_ROWS) - {"vision"}):   # every row but vision builds on taco-sim's
        # base and iteration 1; as a prerequisite alone it stops at the bench's two iterations, so
        # --iterations 3 on another row does not run a third iteration of taco-sim too
        go("taco-sim", iterations=None if "taco-sim" in want else min(ITERATIONS, prof.get("iterations", ITERATIONS)))
    for row in ("rft", "rft" + REG):
        if row in want:
            go(row, "rft", links={**shared_base, **pi0, **it1})
    for row in (r + sfx for r in PI0_RFT_ROWS for sfx in ("", REG)):  # π₀ and its rollouts the PI0_ROWS row's
        if row in want:
            kin = next((base / n for n in (PI0_RFT_ROWS[row.removesuffix(REG)] + sfx for sfx in (REG, ""))
                        if (base / n / "base" / "policy").exists()), None)
            made = {} if kin is None else {k: v for k, v in {
                "base/policy": kin / "base" / "policy", "base/eval.json": kin / "base" / "eval.json",
                "iter-1/source": kin / "iter-1" / "source"}.items() if v.exists()}
            go(row, "rft", links={**shared_base, **made})
    vis = base / "vision"
    if want & {"vision", "dreamgen", "notac", "vision-demo-fail-zero", "vision-demo-fail-nocorr"}:
        go("vision", links=shared_base, open_filter=True)
    vis_base = {**shared_base, **{f"base/{p}": vis / "base" / p for p in ("policy", "eval.json", "idvm")}}
    if "vision-demo-fail-zero" in want:  # vision's π₀, U₀ and iteration-1 curation; demo-fail-zero's D_train, labels
        go("vision-demo-fail-zero", open_filter=True, links={**vis_base, **{f"iter-1/{p}": vis / "iter-1" / p for p in (
            "source", "progress", "anchored", "bounds.json", "candidates", "kept", "replay.json", "refit")}})
    if "vision-demo-fail-nocorr" in want:  # vision's π₀, U₀, rollouts and anchors; no correction kept
        go("vision-demo-fail-nocorr", "vision-demo-fail-nocorr", open_filter=True, links={
            **vis_base,
            **{f"iter-1/{p}": vis / "iter-1" / p for p in ("source", "progress", "anchored", "candidates")}})
    if "dreamgen" in want:
        go(
            "dreamgen",
            "dreamgen",
            links={**shared_base, **pi0, **it1, "base/idvm": vis / "base/idvm"},
            dg_k1=prof["dg_k1"],
            dg_k2=prof["dg_k2"],
        )
    if "taco-vtdit" in want:
        go(
            "taco-vtdit",
            links={
                **shared_base,
                **pi0,
                **it1,
                "base/idvm": ts / "base/idvm",
                "iter-1/progress": ts / "iter-1/progress",
                "iter-1/anchored": ts / "iter-1/anchored",
            },
        )
    if "nofilter" in want:
        go(
            "nofilter",
            links={
                **shared_base,
                **pi0,
                **it1,
                "base/idvm": ts / "base/idvm",
                **{f"iter-1/{p}": ts / "iter-1" / p for p in ("progress", "anchored", "candidates")},
            },
            open_filter=True,
        )
    # rows that differ from taco-sim only after its iteration-1 anchors
    same_anchors = {**shared_base, **pi0, **it1, "base/idvm": ts / "base/idvm",
                    **{f"iter-1/{p}": ts / "iter-1" / p for p in ("progress", "anchored")}}
    for row in ("commanded", "zoffset", "retry", "clean", "clean-retry", "commanded-retry", "aim-commanded",
                "demo-fail-commanded", *(r + sfx for r in ("demo-fail-clean-retry", "demo-fail-narrow-retry",
                                                           "demo-fail-commanded-retry", "demo-fail-narrow-retry-idvm2",
                                                           "demo-fail-narrow-retry-a0")
                                         for sfx in ("", REG))):
        if row in want:  # the loop class is the row's (-reg changes the training options alone)
            go(row, row.removesuffix(REG), links=same_anchors)
    for row in ("aim", "taco-retry", *(r + sfx for r in ("demo-fail-zero-retry", *PAPER_K1_ROWS) for sfx in ("", REG))):
        if row in want:
            go(row, links=same_anchors)
    # rows whose iteration-1 curation is taco-sim's (everything up to the kept corrections)
    same_curation = {**same_anchors, **{f"iter-1/{p}": ts / "iter-1" / p for p in (
        "bounds.json", "candidates", "kept", "replay.json", "refit")}}
    for row in ("demo-start", "demo-start" + REG):  # D_train(0) = D_demo: the labelled rollouts are taco-sim's
        if row in want:
            go(row, links={**same_curation, "iter-1/labelled": ts / "iter-1" / "labelled"})
    for row in ("fail-zero", "demo-fail-zero", "demo-fail-zero" + REG):  # the failed rollouts' labels differ
        if row in want:
            go(row, links=same_curation)
    for row in ("demo-fail-nocorr", "demo-fail-nocorr" + REG):  # taco-sim's candidates, none of them kept
        if row in want:
            go(row, row.removesuffix(REG), links={**same_anchors, "iter-1/candidates": ts / "iter-1" / "candidates"})
    for row in ("demo-fail-nocorr-x4", "demo-fail-nocorr-x4" + REG):  # π₀ and U₀ taco-sim's; its own rollouts
        if row in want:
            go(row, row.removesuffix(REG), links={**shared_base, **pi0, "base/idvm": ts / "base/idvm"})

    def own_pi0(d: Path) -> dict:
        """A PI0_ROWS row's π₀ and iteration 1 up to its candidates, in row directory ``d``."""
        return {**{f"base/{p}": d / "base" / p for p in ("policy", "eval.json")},
                **{f"iter-1/{p}": d / "iter-1" / p for p in ("source", "progress", "anchored", "candidates")}}

    for row in (r + sfx for r in PI0_ROWS for sfx in ("", REG)):  # U₀ taco-sim's; its own π₀ and rollouts
        if row in want:
            # ROW and ROW-reg warm-start π₀ alike: one links the other's π₀ and iteration 1 if made
            kin = base / (row.removesuffix(REG) if row.endswith(REG) else row + REG)
            links = {**shared_base, "base/idvm": ts / "base/idvm",
                     **(own_pi0(kin) if (kin / "base" / "policy").exists() else {})}
            if draw:  # another draw of π_k, k >= 1: π₀ and iteration 1's rollouts and anchors are draw 0's
                links = {**links, **own_pi0(go(row, "demo-fail-nocorr", links=links, prerequisite=True))}
            go(row, "demo-fail-nocorr", links=links)
    if "taco-sim" + REG in want:  # iteration 1's D_train is taco-sim's; its π₁ is not
        go("taco-sim" + REG, links={**same_curation, "iter-1/labelled": ts / "iter-1" / "labelled"})
    if "pair" in want:  # its own IDVM: U₀, the anchors and the labels differ from iteration 1 on
        go("pair", links={**shared_base, **pi0, **it1})
    for row in ("demo-fail-narrow-retry-pair", "demo-fail-narrow-retry-pair" + REG):  # the same, narrow's loop
        if row in want:
            go(row, row.removesuffix(REG), links={**shared_base, **pi0, **it1})
    if "oracle" in want:
        go("oracle", "oracle", links={**shared_base, **pi0, **it1, "base/idvm": ts / "base/idvm"})
    if "notac" in want:
        go(
            "notac",
            links={
                **shared_base,
                **{f"base/{p}": vis / "base" / p for p in ("policy", "eval.json")},
                "base/idvm": ts / "base/idvm",
                "iter-1/source": vis / "iter-1/source",
            },
        )
    if "w" in want:
        from tacodata.dataset import atomic_write_text

        r = recipe_for(task, seed, prof, threads=threads, row="taco-sim")  # the held-out scenes every row is scored on
        for name in w_of:
            d = base / name
            trained = json.loads((d / "iter-2" / "policy" / "config.json").read_text())["guidance"]
            (d / "ablation-w").mkdir(exist_ok=True)
            grid = res.setdefault(w_key(name), {})
            for w in w_grid:
                p = d / "ablation-w" / f"w{w}.json"
                if not p.exists() and w == trained and (d / "iter-2" / "eval.json").exists():
                    # the row's own evaluation is this one: the same policy, scenes, noise and w
                    doc = json.loads((d / "iter-2" / "eval.json").read_text())
                    doc["reused"] = str(d / "iter-2" / "eval.json")
                    atomic_write_text(p, json.dumps(doc, indent=2))
                if not p.exists():
                    doc = timed_breakdown(r, d / "iter-2" / "policy", guidance=w)
                    atomic_write_text(p, json.dumps(doc, indent=2))
                    log(f"[{task} s{seed} {name} w={w}] success {doc['success_rate']:.0%}")
                doc = json.loads(p.read_text())
                grid[str(w)] = {k: doc[k] for k in W_FIELDS}
            save(res)
    return res


def collect(out: Path) -> dict:
    """Results from the row directories' eval files alone (``--collect``): an interrupted piece's
    finished evaluations, in the same shape as ``results.json``."""
    res: dict = {}
    for task_dir in sorted(p for p in out.iterdir() if p.is_dir() and recipe_task(p.name)):
        for seed_dir in sorted(task_dir.glob("seed-*")):
            seed = seed_dir.name.removeprefix("seed-")
            for row_dir in sorted(p for p in seed_dir.iterdir() if p.is_dir()):
                if split_draw(row_dir.name)[0] not in MAIN_ROWS + ABLATION_ROWS:
                    continue
                doc: dict = {"iterations": [], "partial": True}
                b = row_dir / "base" / "eval.json"
                if b.exists():
                    ev = json.loads(b.read_text())
                    doc["base_policy"] = _summary_of(ev)
                    doc["base_breakdown"] = ev.get("classes")
                for k in (1, 2):
                    e = row_dir / f"iter-{k}" / "eval.json"
                    if e.exists():
                        doc["iterations"].append({"iteration": k, **_summary_of(json.loads(e.read_text()))})
                doc["diagnostics"] = diagnose(row_dir, task_dir.name) if not is_rft(row_dir.name) else []
                res.setdefault(task_dir.name, {}).setdefault(seed, {})[row_dir.name] = doc
            for w_dir in sorted(seed_dir.glob("*/ablation-w")):
                grid = {}
                for f in sorted(w_dir.glob("w*.json"), key=lambda f: float(f.stem[1:])):
                    ev = json.loads(f.read_text())
                    grid[str(float(f.stem[1:]))] = {k: ev[k] for k in W_FIELDS}
                if grid:
                    res.setdefault(task_dir.name, {}).setdefault(seed, {})[w_key(w_dir.parent.name)] = grid
    return res


def _summary_of(ev: dict) -> dict:
    return {
        "policy_success": ev["success_rate"],
        "policy_wilson95": ev["wilson95"],
        "policy_task_score": ev["task_score"],
        "policy_eval_episodes": ev["episodes"],
    }


def table(results: dict, episodes: int) -> str:
    """Markdown: one line per row and iteration; success (Wilson 95 %, pooled over seeds), TS
    (mean over seeds, and each seed)."""
    from tacodata.sim.deploy import wilson

    def cell(evals):
        n = sum(e["n"] for e in evals)
        wins = round(sum(e["success"] * e["n"] for e in evals))
        lo, hi = wilson(wins, n)
        ts = [e["ts"] for e in evals]
        return (
            f"{wins / n:.3f} [{lo:.3f}, {hi:.3f}]",
            f"{sum(ts) / len(ts):.3f}",
            " / ".join(f"{t:.3f}" for t in ts),
            n,
        )

    lines = [
        "| task | row | iteration | success (Wilson 95 %) | task score | TS per seed | episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    names = {
        "base": "base policy π₀",
        "rft": "RFT",
        "dreamgen": "DreamGen-like",
        "vision": "vision-only TACO",
        "taco-sim": "TACO (sim)",
        "taco-vtdit": "TACO (vtdit)",
        "nofilter": "ablation: no filter",
        "commanded": "ablation: commanded actions",
        "pair": "ablation: two-frame IDVM",
        "demo-start": "ablation: D_train(0) = the demos (Algorithm 1)",
        "fail-zero": "ablation: failed rollouts y = 0 on every frame",
        "demo-fail-zero": "ablation: D_train(0) = the demos, failed rollouts y = 0 on every frame",
        "demo-fail-zero-reg": "ablation: demo-fail-zero, post-training with π₀'s tactile dropout and noise",
        "demo-fail-zero-retry": "ablation: demo-fail-zero with sim:retry corrections (lift off a jam, re-insert)",
        "demo-fail-zero-retry-reg": "ablation: demo-fail-zero-retry, post-training with π₀'s tactile dropout "
                                    "and noise",
        "demo-fail-clean-retry": "diagnostic: demo-fail-zero with the clean-retry row's corrections",
        "demo-fail-clean-retry-reg": "diagnostic: demo-fail-clean-retry, post-training with π₀'s tactile dropout "
                                     "and noise",
        "demo-fail-narrow-retry": "diagnostic: demo-fail-clean-retry with the IDVM's action labels",
        "demo-fail-narrow-retry-reg": "diagnostic: demo-fail-narrow-retry, post-training with π₀'s tactile dropout "
                                      "and noise",
        "demo-fail-narrow-retry-pair": "ablation: demo-fail-narrow-retry with the two-frame IDVM",
        "demo-fail-narrow-retry-pair-reg": "ablation: demo-fail-narrow-retry-pair, post-training with π₀'s tactile "
                                           "dropout and noise",
        "demo-fail-narrow-retry-idvm2": "diagnostic: demo-fail-narrow-retry, its corrections labelled by a "
                                        "two-frame IDVM trained for the actions",
        "demo-fail-narrow-retry-idvm2-reg": "diagnostic: demo-fail-narrow-retry-idvm2, post-training with π₀'s "
                                            "tactile dropout and noise",
        "demo-fail-narrow-retry-a0": "diagnostic: demo-fail-narrow-retry with the anchor frame's action label "
                                     "commanded",
        "demo-fail-narrow-retry-a0-reg": "diagnostic: demo-fail-narrow-retry-a0, post-training with π₀'s tactile "
                                         "dropout and noise",
        "demo-fail-nocorr": "ablation: demo-fail-zero without corrections (the demos and the labelled rollouts)",
        "demo-fail-nocorr-reg": "ablation: demo-fail-nocorr, post-training with π₀'s tactile dropout and noise",
        "demo-fail-nocorr-x4": "ablation: demo-fail-nocorr with four times the rollouts per iteration",
        "demo-fail-nocorr-x4-reg": "ablation: demo-fail-nocorr-x4, post-training with π₀'s tactile dropout and noise",
        "vision-demo-fail-nocorr": "ablation: vision-only TACO with demo-fail-nocorr's D_train and labels",
        "demo-fail-nocorr-d08": "ablation: demo-fail-nocorr from its own π₀, warm-started with tactile dropout 0.8",
        "demo-fail-nocorr-d08-reg": "ablation: demo-fail-nocorr-d08, post-training with its π₀'s tactile dropout "
                                    "(0.8) and noise",
        "demo-fail-nocorr-c1": "ablation: demo-fail-nocorr re-planning every action while the fingertips press "
                               "(rollouts, evaluations, π_k)",
        "demo-fail-nocorr-c1-reg": "ablation: demo-fail-nocorr-c1, post-training with π₀'s tactile dropout and noise",
        "demo-fail-commanded-retry": "ablation: demo-fail-zero-retry with commanded actions",
        "demo-fail-commanded-retry-reg": "ablation: demo-fail-commanded-retry, post-training with π₀'s tactile "
                                         "dropout and noise",
        "demo-fail-zero-retry-k32": "ablation: demo-fail-zero-retry with K1 = 32 candidates per anchor",
        "demo-fail-zero-retry-k32-reg": "ablation: demo-fail-zero-retry-k32, post-training with π₀'s tactile "
                                        "dropout and noise",
        "rft-reg": "ablation: RFT, post-training with π₀'s tactile dropout and noise",
        "rft-c1": "ablation: RFT re-planning every action while the fingertips press (demo-fail-nocorr-c1's π₀)",
        "rft-c1-reg": "ablation: rft-c1, post-training with π₀'s tactile dropout and noise",
        "taco-sim-reg": "ablation: TACO (sim), post-training with π₀'s tactile dropout and noise",
        "demo-start-reg": "ablation: demo-start (Algorithm 1's D_train and labels), post-training with π₀'s "
                          "tactile dropout and noise",
        "demo-fail-commanded": "ablation: demo-fail-zero with commanded actions",
        "oracle": "diagnostic: anchors at the true onset",
        "vision-demo-fail-zero": "ablation: vision-only TACO with demo-fail-zero's D_train and labels",
        "zoffset": "diagnostic: sim generator z offset 1.5 mm",
        "retry": "diagnostic: z offset 1.5 mm + expert re-timed (retry)",
        "clean": "diagnostic: commanded actions, generator offset 1 mm, no noise",
        "clean-retry": "diagnostic: the clean row with the expert re-timed (retry)",
        "taco-retry": "ablation: sim:retry (the expert re-timed)",
        "commanded-retry": "ablation: sim:retry + commanded actions",
        "aim": "ablation: sim:aim (the corrections' grasp aimed)",
        "aim-commanded": "ablation: sim:aim + commanded actions",
        "notac": "ablation: policy without tactile",
    }
    for task, seeds in results.items():

        def gather(row, it, seeds=seeds):
            evs = []
            for s in seeds.values():
                doc = s.get(row)
                if doc is None:
                    continue
                if it == 0:
                    b = doc.get("base_policy")
                    if b:
                        evs.append(
                            {
                                "success": b["policy_success"],
                                "ts": b["policy_task_score"],
                                "n": b["policy_eval_episodes"],
                            }
                        )
                else:
                    its = [x for x in doc["iterations"] if x["iteration"] == it and "policy_success" in x]
                    if its:
                        evs.append(
                            {
                                "success": its[0]["policy_success"],
                                "ts": its[0]["policy_task_score"],
                                "n": its[0]["policy_eval_episodes"],
                            }
                        )
            return evs

        for label, row in (("base", "taco-sim"), ("vision π₀ (no tactile)", "vision")):
            evs = gather(row, 0)
            if evs:
                c = cell(evs)
                name = names["base"] if label == "base" else label
                lines.append(f"| {task} | {name} | 0 | {c[0]} | {c[1]} | {c[2]} | {c[3]} |")
        drawn = sorted({key for s in seeds.values() for key in s if split_draw(key)[1] and not is_w_key(key)})
        for row in [*TABLE_ROWS, *drawn]:
            plain, k = split_draw(row)
            label = names[plain] + (f" (training draw {k})" if k else "")
            for it in (1, 2):
                evs = gather(row, it)
                if evs:
                    c = cell(evs)
                    lines.append(f"| {task} | {label} | {it} | {c[0]} | {c[1]} | {c[2]} | {c[3]} |")
        for key in sorted({k for s in seeds.values() for k in s if is_w_key(k)}):
            plain, k = split_draw(key.removeprefix("w:") if key != "w" else "taco-sim")
            label = ("TACO (sim)" if plain == "taco-sim" else f"`{plain}`") + (f" (training draw {k})" if k else "")
            for w in sorted({float(w) for s in seeds.values() for w in s.get(key, {})}):
                evs = [
                    {
                        "success": s[key][str(w)]["success_rate"],
                        "ts": s[key][str(w)]["task_score"],
                        "n": s[key][str(w)]["episodes"],
                    }
                    for s in seeds.values()
                    if str(w) in s.get(key, {})
                ]
                if evs:
                    c = cell(evs)
                    row = f"ablation: {label} π₂ at w = {w}"
                    lines.append(f"| {task} | {row} | 2 | {c[0]} | {c[1]} | {c[2]} | {c[3]} |")
    lines += [
        "",
        "Failures of π₀ on the held-out episodes (classes from the simulator's metrics: `failure_class`):",
        "",
        "| task | seed | policy | episodes | classes |",
        "|---|---|---|---|---|",
    ]
    for task, seeds in results.items():
        for seed, s in seeds.items():
            for row, name in (("taco-sim", "π₀"), ("vision", "π₀ without tactile")):
                doc = s.get(row)
                if doc and doc.get("base_breakdown"):
                    n = sum(doc["base_breakdown"].values())
                    cls = ", ".join(f"{k} {v}" for k, v in sorted(doc["base_breakdown"].items(), key=lambda kv: -kv[1]))
                    lines.append(f"| {task} | {seed} | {name} | {n} | {cls} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, 10 episodes per row (<= 10 min)")
    ap.add_argument("--ablations", action="store_true", help="the ablation rows instead of the main rows")
    ap.add_argument("--rows", default=None, help="comma-separated rows (default: the main rows, or the ablations)")
    ap.add_argument("--tasks", default=",".join(DEFAULT_TASKS),
                    help=f"comma-separated simulator tasks (default: {','.join(DEFAULT_TASKS)})")
    ap.add_argument("--seeds", default=None, help="comma-separated training seeds (default: the profile's)")
    ap.add_argument("--episodes", type=int, default=None, help="held-out evaluation episodes per row")
    ap.add_argument("--warm-steps", type=int, default=None, help="π₀ training steps (profile's by default)")
    ap.add_argument("--steps", type=int, default=None, help="post-training steps per iteration")
    ap.add_argument("--demos", type=int, default=None, help="demonstrations in the annotated set")
    ap.add_argument("--annotated", type=int, default=None,
                    help="scripted (teleoperation-like) episodes in the annotated set besides the demos (main: 48)")
    ap.add_argument("--rollouts", type=int, default=None, help="policy rollouts per iteration (main: 16)")
    ap.add_argument("--iterations", type=int, default=None, help=f"iterations per row ({ITERATIONS})")
    ap.add_argument("--batch-size", type=int, default=None, help="policy batch size")
    ap.add_argument("--idvm-steps", type=int, default=None, help="IDVM (value model) training steps")
    ap.add_argument("--k1", type=int, default=None, help="segments imagined per anchor (profile's 8; the paper's 32)")
    ap.add_argument("--k2", type=int, default=None, help="segments kept per anchor (profile's 4; the paper's 8)")
    ap.add_argument("--ratio", default=None,
                    help="label ratio real:imagined, 1:N (the recipe's 1:1; the paper's Table 4 runs 1:2 to 1:16)")
    ap.add_argument("--max-anchors", type=int, default=None,
                    help="anchors imagined from per failed rollout (profile's 3; the paper's 10)")
    ap.add_argument("--draw", type=int, default=0,
                    help=f"another training draw K of the rows' post-trained policies (seed S + {DRAW_SEED_STEP}·K) "
                         "into ROW.drawK, on the π₀ and iteration-1 curation the row links (taco-sim's or vision's)")
    ap.add_argument("--w-of", default="taco-sim",
                    help="with --rows w: comma-separated row directories (ROW or ROW.drawK) whose π₂ the w grid "
                         "evaluates, into ROW/ablation-w (default: taco-sim)")
    ap.add_argument("--w-grid", default=",".join(map(str, W_GRID)),
                    help="with --rows w: the guidance weights to evaluate (default: the issue's %(default)s)")
    ap.add_argument("--guidance", type=float, default=None,
                    help="w in every trained policy's config: what each π_k collects rollouts and is evaluated at "
                         "(default: train_policy's 1.5)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument(
        "--collect",
        action="store_true",
        help="run nothing: the table from every finished evaluation under --out (collected.json)",
    )
    args = ap.parse_args()

    os.environ.setdefault("MUJOCO_GL", "egl")
    # Mesa's llvmpipe renders in the calling thread: the same pixels (checked), half the wall time
    # per frame on a busy 2-core machine (0.42 against 1.04 s per 45-frame evaluation episode)
    os.environ.setdefault("LP_NUM_THREADS", "0")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    prof = dict(PROFILES["quick" if args.quick else "main"])
    for key in ("episodes", "warm_steps", "steps", "demos", "annotated", "rollouts", "iterations", "batch_size",
                "idvm_steps", "k1", "k2", "max_anchors", "ratio", "guidance"):
        if getattr(args, key) is not None:
            prof[key] = getattr(args, key)
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else prof["seeds"]
    rows = args.rows.split(",") if args.rows else list(ABLATION_ROWS if args.ablations else MAIN_ROWS)
    bad = [r for r in rows if r not in ONLY_ROWS + MAIN_ROWS + ABLATION_ROWS]
    if bad:
        ap.error(f"unknown row {bad[0]!r}; rows: {', '.join(ONLY_ROWS + MAIN_ROWS + ABLATION_ROWS)}")
    if "base" in rows and len(rows) > 1:
        ap.error("--rows base runs π₀ alone; every other row includes it")
    if args.draw < 0 or (args.draw and set(rows) & set(NO_DRAW_ROWS)):
        ap.error(f"--draw takes K >= 0, and rows that link their π₀ (not {', '.join(NO_DRAW_ROWS)})")
    if args.guidance is not None and not (math.isfinite(args.guidance) and args.guidance >= 1):
        ap.error(f"--guidance takes w >= 1 (u = u_null + w (u_1 - u_null)), got {args.guidance}")
    tasks = args.tasks.split(",")
    bad = [t for t in tasks if recipe_task(t) is None]
    if bad:
        ap.error(f"unknown task {bad[0]!r}: a simulator task whose name starts with one of {', '.join(TASKS)}")
    out = args.out or ROOT / "benchmarks" / "out" / ("policy-quick" if args.quick else "policy")
    w_of = tuple(args.w_of.split(","))
    try:
        w_grid = tuple(float(w) for w in args.w_grid.split(","))
    except ValueError:
        w_grid = ()
    if not w_grid or not all(math.isfinite(w) and w >= 0 for w in w_grid):
        ap.error(f"--w-grid takes comma-separated numbers >= 0, got {args.w_grid!r}")
    if w_grid != W_GRID and "w" not in rows:
        ap.error("--w-grid sets the w row's guidance weights: add w to --rows")
    if w_of != ("taco-sim",):
        if "w" not in rows:
            ap.error("--w-of names the rows whose π₂ the w row evaluates: add w to --rows")
        bad = [n for n in w_of if split_draw(n)[0] not in TABLE_ROWS]
        if bad:
            ap.error(f"--w-of {bad[0]!r}: not a post-trained row ({', '.join(TABLE_ROWS)}, or ROW{DRAW}K)")
        missing = [p for t in tasks for s in seeds for n in w_of
                   if not (p := out / t / f"seed-{s}" / n / "iter-2" / "policy").exists()]
        if missing:
            ap.error(f"--w-of: no π₂ at {missing[0]} (run its row first)")
    import torch  # after the argument checks: a bad command line fails in a second

    torch.set_num_threads(args.threads)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    if args.collect:
        res = collect(out)
        (out / "collected.json").write_text(json.dumps({"results": res}, indent=2))
        md = table(res, prof["episodes"])
        (out / "table-collected.md").write_text(md + "\n")
        print(md)
        return

    def log(msg):
        print(f"{time.perf_counter() - t_start:7.1f}s {msg}", file=sys.stderr, flush=True)

    from tacodata.errors import RecipeChanged, TacoError

    raw_path = out / "results.json"
    raw: dict = {"results": {}}
    for task in tasks:
        for seed in seeds:
            t0 = time.perf_counter()

            def save(res, task=task, seed=seed, t0=t0):
                # re-read under a lock: another piece (another process) may have written since
                import fcntl

                with open(out / ".results.lock", "w") as lock:
                    fcntl.flock(lock, fcntl.LOCK_EX)
                    _save_locked(res, task, seed, t0)

            def _save_locked(res, task, seed, t0):
                doc = json.loads(raw_path.read_text()) if raw_path.exists() else {"results": {}}
                doc["results"].setdefault(task, {}).setdefault(str(seed), {}).update(res)
                doc.setdefault("timing", {})[f"{task}/seed-{seed}/{','.join(rows)}"] = round(
                    time.perf_counter() - t0, 1
                )
                doc.setdefault("profile", {})["quick" if args.quick else "main"] = prof
                doc.setdefault("machine", {})[f"{task}/seed-{seed}"] = {
                    "python": platform.python_version(),
                    "cpus": os.cpu_count(),
                    "load_avg": os.getloadavg(),
                    "threads": args.threads,
                }
                tmp = raw_path.with_name(f".{raw_path.name}.{os.getpid()}")
                tmp.write_text(json.dumps(doc, indent=2))
                tmp.replace(raw_path)
                raw.clear()
                raw.update(doc)

            try:
                run_task_seed(task, seed, prof, out, rows, args.threads, log, save, draw=args.draw, w_of=w_of,
                              w_grid=w_grid)
            except TacoError as exc:  # e.g. a rerun with another recipe: one line, what finished stays
                hint = (" (here: give the options that --out was made with, e.g. --steps, --guidance, --demos)"
                        if isinstance(exc, RecipeChanged) else "")
                print(f"error: {exc}{hint}", file=sys.stderr)
                raise SystemExit(2) from None
    raw = json.loads(raw_path.read_text())
    md = table(raw["results"], prof["episodes"])
    (out / "table.md").write_text(md + "\n")
    print(md)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s; raw JSON: {raw_path}")


if __name__ == "__main__":
    main()

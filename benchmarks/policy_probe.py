"""Small policy experiments behind RESULTS-policy.md and docs/sim.md (issue 16), one subcommand each:

    uv run python benchmarks/policy_probe.py sim TASK [--n 12] [--seed 7]
        the scripted expert and base policy on N seeds: outcome, erased share, mean press force, and
        the episode's hidden parameter (board height, stiffness), physics only
    uv run python benchmarks/policy_probe.py base TASK OUT [--demos 6] [--seed 0] [--no-tactile] [--episodes 30]
                                               [--data DIR] [--option K=V ...]
        π₀ alone: DEMOS expert demos, label, train_policy (1500 steps, batch 64), held-out breakdown
    uv run python benchmarks/policy_probe.py post DATA INIT OUT [--drop KIND ...] [--drop-failures KIND ...]
                                               [--anchors LO:HI] [--oracle-onset] [--inserted-only ITER] [--ratio N]
                                               [--labels-one] [--binary-grip T] [--bc] [--option K=V ...]
        post-train from INIT on DATA (800 steps, the loop's warm start), optionally without some kinds of
        episode (annotated, imagined, policy) or their failures, or of the corrections anchored outside
        [LO, HI), with failed rollouts labelled at the simulator's onset instead of t*, with every
        label 1, with the policy rollouts' grip set to what a binary hand with threshold T executed,
        without ITER/kept's corrections that do not end inserted (insert; re-simulated), with the corrections
        capped at N x the rollouts' frames (the label stage's --ratio 1:N), or as BC, then the held-out
        breakdown
    uv run python benchmarks/policy_probe.py eval TASK POLICY OUT [--episodes 30] [--guidance W] [--noise-scale S]
                                                  [--n-action-steps K] [--contact-steps K [--contact-force F]]
                                                  [--contact-noise-scale S]
        a trained policy's held-out breakdown, at its own guidance or at W, its flow started from noise of std S,
        re-planning every K actions (trained: 4), or at most every K while the fingertips press, with noise of
        std S at the chunks sampled while they press
    uv run python benchmarks/policy_probe.py ceiling EVAL.json ... [--expert 0.971]
        pooled evaluations: success [Wilson 95 % over the pooled episodes], task score, each failure class
        (count, mean task score), and the task score if every episode that grasped scored the expert's:
        what a policy that only presses better could reach
    uv run python benchmarks/policy_probe.py trace TASK POLICY [--episode 0]
        one held-out episode, frame by frame: TCP, object, gripper command, dz, the board's normal force
    uv run python benchmarks/policy_probe.py reach TASK POLICY|expert [--episodes 40] [--out F]
        where the grasp is aimed: at the gripper's close, the slope of TCP x/y on the object's and
        the offset between them, over held-out scenes
    uv run python benchmarks/policy_probe.py labels POLICY DATA
        how far the label moves the policy's chunk on DATA's frames (label 1, 0, null; same noise)
    uv run python benchmarks/policy_probe.py spread DATA POLICY ... [--frames 16]
        how widely each policy samples its actions on DATA's approach frames (std over 8 noise draws)
    uv run python benchmarks/policy_probe.py fit POLICY DATA
        per episode of DATA: the policy's sampled chunk against the recorded actions, and the
        commanded z the recorded actions add up to at the wipe's approach and press
    uv run python benchmarks/policy_probe.py byparam TASK EVAL.json ...
        an evaluation's successes and mean press force by quartile of the hidden parameter
    uv run python benchmarks/policy_probe.py anchors PROGRESS ... [--rule Δ:ε ...] [--median W ...]
        where the stall rule puts t* against the simulator's onset, for several Δ, ε and median filters
    uv run python benchmarks/policy_probe.py bounds RUN ...
        the share of each iteration's candidates that passes the tactile checks, with the annotated
        set's bounds and with bounds recalibrated on the annotated set plus rollouts 1..k
    uv run python benchmarks/policy_probe.py idvm-error ITER OUT MODEL ...
        each IDVM's action error on ITER's kept corrections, against the simulator's commanded actions
    uv run python benchmarks/policy_probe.py label-error ITER ...
        the kept corrections' stored action labels against the commanded actions: at the anchor frame,
        after it, and summed over a correction
    uv run python benchmarks/policy_probe.py idvm-size ITER OUT SIZE ... [--frames 1|2] [--steps 300]
        the IDVM's action error on ITER's kept corrections with its frames (annotated set, training,
        the corrections re-simulated) at each SIZE px
    uv run python benchmarks/policy_probe.py corrections ITER [--horizon 12] [--offset-std X Y Z] [--subset OUT]
                                               [--retry]
        each correction of ITER/train re-simulated from its seed: catch-up, share erased, peak force; the
        IDVM's action labels against the commanded ones; optionally the set with only the erasing ones
    uv run python benchmarks/policy_probe.py grip-dips TASK POLICY DEMOS [--episodes 40] [--clip K|none]
        held-out episodes of a tactile policy: where it commands the hand open after the close, and how far
        out of the training data (DEMOS, z-scores by the policy's own normaliser) its tactile input is there;
        with --clip, the policy's tactile_clip set to K at inference (none: off)
    uv run python benchmarks/policy_probe.py jam-offset ITER ...
        insert only: at every jammed frame of ITER/anchored's failed rollouts (peg–block contact, peg above
        the hole), which way the hole is (x/y, mm) and how well a ridge regression on the tactile input,
        the joint state or both predicts it (leave one episode out); then, per kept correction of ITER/kept,
        whether its action labels' x/y move and its commanded one point at the hole
    uv run python benchmarks/policy_probe.py candidates ITER ...
        insert only: every imagined candidate of ITER re-simulated from its anchor and seed; the share that ends
        inserted, among all, the kept and the rest; how well the filter's gain and U's last p̂ tell them apart
        (AUC); and the kept share inserted above thresholds on the gain and on the last p̂. With --features,
        also the AUC of the mean of the last 3 / 5 p̂, the TCP height and ridge fits on the last frame's
        tactile and joint state (one parent rollout left out)
    uv run python benchmarks/policy_probe.py horizon ITER ... [--horizons 12,24,36]
        insert only: every imagined candidate of ITER re-simulated from its anchor and seed for H steps, for
        each H: the share that ends inserted and that is inserted at some frame (does a longer correction
        finish the insertion?)

Every evaluation uses ``bench_policy.evaluate_breakdown`` on ``eval_seeds(0, N)``, the benchmark's scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

HIDDEN = {"wipe_whiteboard_touch": 4, "wipe_whiteboard_height": 4, "wipe_whiteboard_spring": 6,
          "wipe_whiteboard_servo": 6, "wipe_whiteboard_press": 6, "insert_touch": 5}


def hidden(task: str, seed: int) -> float | None:
    """The scene's hidden plan parameter (height in m, or stiffness in N/m), None for other tasks."""
    from tacodata.sim.env import U_PARAMS, SimEnv

    if task not in HIDDEN:
        return None
    with SimEnv(task, size=16, render=False) as env:
        env.reset(seed)
        return float(env.ud[U_PARAMS][HIDDEN[task]])


def cmd_sim(a) -> None:
    from tacodata.sim.episodes import simulate, task_score
    from tacodata.sim.record import episode_seeds

    for src in ("demo", "rollout"):
        rows, scores = [], []
        for s, p in episode_seeds(a.seed, a.n):
            _, side, mets = simulate(a.task, s, source=src, size=64, render=False, policy_seed=p)
            scores.append(task_score(a.task, mets))
            f = [m.get("normal_force", 0.0) for m in mets if m.get("contact")]   # 0 on insert: no press
            rows.append((hidden(a.task, s), side["outcome"], round(mets[-1].get("erased", 0.0), 2),
                         round(float(np.mean(f)), 1) if f else 0.0, round(max(f), 1) if f else 0.0))
        print(f"{src}: {sum(r[1] == 'success' for r in rows)} / {len(rows)} succeed, "
              f"mean task score {np.mean(scores):.3f}")
        for r in sorted(rows, key=lambda r: r[0] if r[0] is not None else 0):
            print(f"  hidden {r[0]}  {r[1]}  erased {r[2]}  mean force {r[3]} N  peak {r[4]} N")


def _evaluate(task: str, policy_dir: Path, episodes: int, out: Path, guidance: float | None = None,
              noise_scale: float | None = None, n_action_steps: int | None = None,
              contact_steps: int | None = None, contact_force: float | None = None,
              contact_noise_scale: float | None = None, early_noise: str | None = None,
              drop_tactile: bool = False) -> None:
    from bench_policy import evaluate_breakdown

    from tacodata.policy.sim_adapter import load_sim_policy

    out.mkdir(parents=True, exist_ok=True)
    pol = load_sim_policy(policy_dir, seed=0, guidance=guidance)
    if noise_scale is not None:
        pol.config.noise_scale = float(noise_scale)
    if n_action_steps is not None:      # inference alone: training's loss is over the whole chunk either way
        pol.config.n_action_steps = int(n_action_steps)
    if contact_steps is not None:       # TacoConfig.contact_action_steps (inference only)
        pol.config.contact_action_steps = int(contact_steps)
    if contact_force is not None:
        pol.config.contact_force = float(contact_force)
    if contact_noise_scale is not None:
        pol.config.contact_noise_scale = float(contact_noise_scale)
    if (noise_scale, n_action_steps, contact_steps, contact_force, contact_noise_scale) != (None,) * 5:
        pol.config.__post_init__()      # TacoConfig's checks on the new values
    if drop_tactile:                    # c_f left out at every chunk, as tactile dropout does in training
        model, features = pol.policy.model, pol.policy.model.tactile_features
        model.tactile_features = lambda tactile, keep=None: None if tactile is None else 0 * features(tactile, keep)
    if early_noise is not None:         # a probe, not a policy option: the flow's noise std by frame
        until, scale = early_noise.split(":")
        _noise_before(pol.policy, int(until), float(scale))
    r = evaluate_breakdown(task, pol, episodes=episodes, seed=0, size=64, length=None)
    (out / "eval.json").write_text(json.dumps(r))
    print(json.dumps({k: r[k] for k in ("success_rate", "wilson95", "task_score", "classes")}))


def _noise_before(policy, frame: int, scale: float) -> None:
    """Chunks ``policy`` samples before episode frame ``frame`` start from noise of std ``scale``
    (the grasp phase: session 35 found noise 0.5 keeps nearly every grasp and presses too hard).
    The frame is the policy's own count of actions since its reset."""
    sample = policy.predict_action_chunk

    def predict(batch, **kwargs):
        if policy._step < frame and "noise_scale" not in kwargs:
            kwargs = {**kwargs, "noise_scale": scale}
        return sample(batch, **kwargs)

    policy.predict_action_chunk = predict


def cmd_base(a) -> None:
    import torch

    from tacodata.policy.training import train_policy
    from tacodata.sim.record import generate
    from tacodata.stages.label import label

    torch.set_num_threads(1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(a.data) if a.data else out / "lab"
    if not a.data and not (out / "lab").exists():
        ds = generate(a.task, out / "demos", demos=a.demos, rollouts=0, seed=a.seed, size=64, workers=1, progress=False)
        label(ds, out=out / "lab", onsets="annotated")
    if not (out / "pol").exists():
        train_policy(data, out / "pol", steps=a.steps, batch_size=64, seed=a.seed, threads=1,
                     use_tactile=not a.no_tactile, options=_options(a.option))
    _evaluate(a.task, out / "pol", a.episodes, out)


def _options(pairs: list[str]) -> dict:
    """``K=V`` policy options: ``true``/``false`` are booleans, a whole number an int (TacoConfig's
    int fields: ``augment_shift=0``, ``n_action_steps=2``), anything else a float."""
    opts = {}
    for kv in pairs:
        k, v = kv.split("=", 1)
        if v.lower() in ("true", "false"):
            opts[k] = v.lower() == "true"
        else:
            try:
                opts[k] = int(v)
            except ValueError:
                opts[k] = float(v)
    return opts


def _kind(r: dict) -> str:
    """demo, annotated (a scripted episode of the annotated set), policy (an outcome-only rollout) or imagined."""
    if r["source"] == "rollout":
        # The annotated set carries keyframes; an outcome-only rollout has none (an empty list once
        # it is aggregated with annotated episodes). RFT's rollouts have no estimated_onset either,
        # so that field cannot tell them apart (it made RFT's rollouts "annotated" until session 17).
        return "annotated" if r.get("keyframes") else "policy"
    return r["source"]


def _ends_inserted(anc, segs) -> list[bool]:
    """Each imagined segment of ``segs`` (candidates or kept) re-simulated from its anchor in ``anc``
    and its generator seed: whether the peg ends in the hole (insert's depth and tolerance)."""
    return [d[-1] for d in _inserted_frames(anc, segs)]


def _imagined_with(segs):
    """The sim generator ``segs`` (candidates, or kept corrections filtered from them) was imagined
    with, from the imagine stage's lineage (``sim:retry`` re-times the expert; a bench loop's
    description gives its spread): re-simulating with another one would count other segments' ends."""
    from bench_policy import described_sim

    import tacodata.dataset as td
    from tacodata.backends import resolve
    from tacodata.backends.sim import SimGenerator
    from tacodata.errors import TacoError

    lin = segs.lineage or {}
    while lin.get("stage") not in (None, "imagine") and lin.get("parents"):  # kept: the filter's parent
        lin = td.open(lin["parents"][0]["path"]).lineage or {}
    spec = str(lin.get("params", {}).get("generator", "sim"))
    described = described_sim(spec)
    if described is not None:
        return described
    try:
        gen = resolve(spec)
    except TacoError:
        gen = None
    if not isinstance(gen, SimGenerator):
        print(f"error: {segs.root} was imagined with {spec!r}, not a sim generator this probe rebuilds",
              file=sys.stderr)
        raise SystemExit(2)
    return gen


def _inserted_frames(anc, segs, horizon: int | None = None) -> list[list[bool]]:
    """Each segment of ``segs`` re-simulated from its anchor and generator seed for ``horizon``
    steps (None: its own length): at every frame, whether the task's ``done`` holds."""
    from tacodata.sim.env import restore_frame

    gen = _imagined_with(segs)
    out = []
    for i, r in enumerate(segs.episodes_sidecar.to_pylist()):
        env = restore_frame(anc, int(anc.from_index[r["parent_episode"]]) + int(r["anchor_frame"]), render=False)
        sl = segs.episode_slice(i)
        steps = sl.stop - sl.start - 1 if horizon is None else horizon
        _, mets = gen.run(env, r["seed"], steps, lambda e: e.metrics())
        env.close()
        out.append([bool(env.spec.done(m)) for m in mets])     # the task's own success test
    return out


def cmd_horizon(a) -> None:
    import tacodata.dataset as td

    # One re-simulation at the longest horizon: a candidate's first H steps do not depend on how many
    # follow (the seeded offset and noise are drawn in step order), so frame H of it is horizon H's end.
    done = []
    for it in a.iter:
        done += _inserted_frames(td.open(Path(it) / "anchored"), td.open(Path(it) / "candidates"), max(a.horizons))
    for h in a.horizons:
        print(f"H = {h}: {len(done)} candidates, {np.mean([d[h] for d in done]):.0%} end inserted, "
              f"{np.mean([any(d[:h + 1]) for d in done]):.0%} inserted at some frame")


def _not_inserted(it) -> set[int]:
    """The generator seeds of ITER/kept's corrections that do not end inserted (a simulator-only check)."""
    import tacodata.dataset as td

    anc, kept = td.open(Path(it) / "anchored"), td.open(Path(it) / "kept")
    rows = kept.episodes_sidecar.to_pylist()
    return {r["seed"] for r, ok in zip(rows, _ends_inserted(anc, kept), strict=True) if not ok}


def cmd_post(a) -> None:
    import torch

    import tacodata.dataset as td
    from tacodata.policy.training import train_policy
    from tacodata.stages.label import advantage_labels

    torch.set_num_threads(1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    data = td.open(a.data)
    drop = set(a.drop)
    rows = data.episodes_sidecar.to_pylist()
    lo, hi = (int(x) for x in a.anchors.split(":")) if a.anchors else (0, 10**9)
    missed = _not_inserted(a.inserted_only) if a.inserted_only else set()
    keep = [r["episode_index"] for r in rows if _kind(r) not in drop
            and not (r["outcome"] == "failure" and _kind(r) in a.drop_failures)
            and not (_kind(r) == "imagined" and not lo <= r["anchor_frame"] < hi)
            and not (_kind(r) == "imagined" and r["seed"] in missed)]
    if a.ratio is not None:
        # the label stage's --ratio 1:N over D_train's rollouts: whole corrections, a seeded permutation
        from tacodata.stages.label import cap_corrections

        lengths = np.asarray(data.lengths)
        kinds = {r["episode_index"]: _kind(r) for r in rows}
        imagined = [e for e in keep if kinds[e] == "imagined"]
        rollout_frames = int(sum(lengths[e] for e in keep if kinds[e] == "policy"))
        chosen = {imagined[i] for i in cap_corrections(lengths[imagined], rollout_frames, a.ratio, a.seed)}
        print(f"--ratio 1:{a.ratio}: {len(chosen)} of {len(imagined)} corrections "
              f"({int(sum(lengths[e] for e in chosen))} frames against {rollout_frames} rollout frames)")
        keep = [e for e in keep if kinds[e] != "imagined" or e in chosen]
    if a.inserted_only:
        print(f"{len(missed)} of {a.inserted_only}'s kept corrections do not end inserted (re-simulated): left out")
    if len(keep) < data.num_episodes:
        print(f"without {sorted(drop)}, the failures of {a.drop_failures} and corrections anchored "
              f"outside [{lo}, {hi}): {len(keep)} of {data.num_episodes} episodes")
        data = td.open(out / "data") if (out / "data").exists() else td.select_episodes(data, keep, out / "data",
                                                                                         stage="subset")
    if a.oracle_onset:
        y = data.column("advantage").copy()
        n = 0
        for r in data.episodes_sidecar.to_pylist():
            if _kind(r) == "policy" and r["outcome"] == "failure" and r.get("eval_failure_onset", -1) >= 0:
                sl = data.episode_slice(r["episode_index"])
                seg = advantage_labels(sl.stop - sl.start, "rollout", "failure", r["eval_failure_onset"])
                n += int((seg != y[sl]).sum())
                y[sl] = seg
        print(f"failed rollouts relabelled at the simulator's onset: {n} frames changed")
        data = td.open(out / "oracle") if (out / "oracle").exists() else td.with_columns(
            data, {"advantage": y}, out / "oracle", stage="test")
    if a.failures_zero:
        # the label stage's before_onset 0: y = 0 on every frame of a failed policy rollout
        y = data.column("advantage").copy()
        n = 0
        for r in data.episodes_sidecar.to_pylist():
            if _kind(r) == "policy" and r["outcome"] == "failure":
                sl = data.episode_slice(r["episode_index"])
                seg = advantage_labels(sl.stop - sl.start, "rollout", "failure", before_onset=0)
                n += int((seg != y[sl]).sum())
                y[sl] = seg
        print(f"failed rollouts labelled y = 0 on every frame: {n} frames changed")
        data = td.open(out / "zeros") if (out / "zeros").exists() else td.with_columns(
            data, {"advantage": y}, out / "zeros", stage="test")
    if a.binary_grip is not None:
        # What the binary hand executed instead of what the policy commanded (the simulator's rule).
        from tacodata.sim.env import executed_grip

        act = data.column("action").copy()
        n = 0
        for r in data.episodes_sidecar.to_pylist():
            if _kind(r) == "policy":
                sl = data.episode_slice(r["episode_index"])
                g = executed_grip(act[sl, 6], a.binary_grip).astype(act.dtype)
                n += int((np.abs(g - act[sl, 6]) > 1e-6).sum())
                act[sl, 6] = g
        print(f"rollouts' grip set to the executed binary command: {n} frames changed")
        data = td.open(out / "binary") if (out / "binary").exists() else td.with_columns(
            data, {"action": act}, out / "binary", stage="test")
    if a.labels_one:
        if "advantage" in data.features:
            print(f"every label set to 1 ({int((data.column('advantage') == 0).sum())} frames were y = 0)")
        else:
            print(f"no labels: every one of the {data.num_frames} frames gets y = 1")
        data = td.open(out / "ones") if (out / "ones").exists() else td.with_columns(
            data, {"advantage": np.ones(data.num_frames, np.int64)}, out / "ones", stage="test")
    if not (out / "policy").exists():
        train_policy(data, out / "policy", steps=a.steps, batch_size=64, seed=a.seed, threads=1, init=a.init,
                     use_advantage=not a.bc, options=_options(a.option))
    _evaluate(a.task, out / "policy", a.episodes, out)


def cmd_eval(a) -> None:
    import torch

    torch.set_num_threads(1)        # one core per probe: two run side by side on the two-core machine
    _evaluate(a.task, Path(a.policy), a.episodes, Path(a.out), a.guidance, a.noise_scale, a.n_action_steps,
              a.contact_steps, a.contact_force, a.contact_noise_scale, a.early_noise, a.drop_tactile)


def cmd_ceiling(a) -> None:
    from collections import defaultdict

    per = [p for f in a.evals for p in json.loads(Path(f).read_text())["per_episode"]]
    by = defaultdict(list)
    for p in per:
        by[p["class"]].append(p["task_score"])
    from tacodata.sim.deploy import wilson

    n, lost = len(per), by.get("no grasp", [])
    wins = sum(p["outcome"] == "success" for p in per)
    lo, hi = wilson(wins, n)
    print(f"{n} episodes: success {wins / n:.3f} [{lo:.3f}, {hi:.3f}], task score "
          f"{np.mean([p['task_score'] for p in per]):.3f}; no grasp {len(lost)} "
          f"({len(lost) / n:.3f}); if every other episode scored {a.expert}: "
          f"{(sum(lost) + a.expert * (n - len(lost))) / n:.3f}")
    for k, v in sorted(by.items(), key=lambda kv: -len(kv[1])):
        print(f"  {k}: {len(v)}, mean task score {np.mean(v):.3f}")


def cmd_trace(a) -> None:
    from tacodata.policy.sim_adapter import load_sim_policy
    from tacodata.sim.deploy import eval_seeds
    from tacodata.sim.env import SimEnv
    from tacodata.sim.episodes import record_episode

    pol = load_sim_policy(a.policy, seed=0)
    acts = []

    def act(obs):
        acts.append(pol.act(obs))
        return acts[-1]

    with SimEnv(a.task, size=64, render=True) as env:
        env.reset(eval_seeds(0, a.episode + 1)[a.episode])
        pol.reset()
        _, side, mets = record_episode(env, act, source="rollout")
    print(f"outcome {side['outcome']}")
    for t, (m, x) in enumerate(zip(mets, acts, strict=False)):
        force = f" board force {m['normal_force']:.0f} N" if "normal_force" in m else ""
        print(f"{t:3d} tcp {np.round(m['tcp'], 3)} object {np.round(m['object'], 3)} grip {x[6]:.2f} "
              f"dz {1000 * x[2]:.1f} mm{force}")


def cmd_servo(a) -> None:
    """Does POLICY lift when the fingertips press harder, as the servo expert does? Along the
    expert's own episodes on N held-out scenes (``eval_seeds(0, N)``), at every stroke frame whose
    press (left.fx + right.fx) is above 3 N, POLICY is asked afresh for its first action with the
    press moved by each of ``--deltas`` N (half on each pad's fx), the flow started from zero noise:
    reset, then fed the episode's last ``tactile_history`` observations with the press moved the
    same (its history is the real one, shifted), a fresh chunk sampled at this frame; with
    ``--constant-history`` it sees this frame alone (reset, its whole history this frame's).
    Reported: the mean z of that action (mm per frame) at each offset and its least-squares slope
    in mm per N, against the expert's (the servo lifts 1 / SERVO_STIFFNESS = 0.4 mm per N of press
    above its 33 N, at most 4 mm).
    Wipe tasks only (their press and stroke)."""
    import torch

    from tacodata.policy.processor_taco import PRESS_CHANNELS
    from tacodata.policy.sim_adapter import load_sim_policy
    from tacodata.sim.deploy import eval_seeds
    from tacodata.sim.env import SimEnv
    from tacodata.sim.episodes import record_episode
    from tacodata.sim.tasks.wipe_whiteboard_servo import CONTACT_FORCE, SERVO_STIFFNESS, press_force

    if not a.task.startswith("wipe_whiteboard"):
        raise SystemExit(f"error: servo probes a wipe_whiteboard task's press, got {a.task}")
    torch.set_num_threads(1)
    pol = load_sim_policy(a.policy, seed=0, guidance=a.guidance)
    pol.config.noise_scale = 0.0
    deltas = [float(x) for x in a.deltas.split(",")]
    dz = {d: [] for d in deltas}
    expert_dz, force = [], []
    history = 1 if a.constant_history else pol.config.tactile_history

    def moved(obs, d):
        tac = np.array(obs["observation.tactile"], np.float32)
        tac[list(PRESS_CHANNELS)] += d / 2         # left.fx and right.fx, the press the policy reads
        return {**obs, "observation.tactile": tac}

    with SimEnv(a.task, size=64, render=True) as env:
        for s in eval_seeds(0, a.episodes):
            env.reset(s)
            frames = env._plan[0]
            press, end = frames[env.spec.phases["press"]], frames[env.spec.phases["wipe_end"]]
            seen = []

            def act(obs, press=press, end=end, seen=seen):
                x = env.expert_action()
                seen.append(obs)
                f = press_force(obs["observation.tactile"])
                if press <= env.t and env.t + 1 <= end and f > CONTACT_FORCE:   # the servo's frames, not the lift
                    force.append(f)
                    expert_dz.append(1000 * float(x[2]))
                    for d in deltas:
                        pol.reset()
                        for past in seen[-history:-1]:          # the history, shifted the same
                            pol.act(moved(past, d))
                        pol.policy._queue.clear()               # a fresh chunk at this frame
                        dz[d].append(1000 * float(pol.act(moved(obs, d))[2]))
                return x

            record_episode(env, act, source="rollout")
    mean = {d: round(float(np.mean(v)), 3) for d, v in dz.items()}
    slope = float(np.polyfit(deltas, [mean[d] for d in deltas], 1)[0])
    ef = np.array(force)
    res = {"policy": a.policy, "episodes": a.episodes, "frames": len(force), "guidance": a.guidance,
           "history": "constant" if a.constant_history else "real, shifted",
           "mean_press_N": round(float(ef.mean()), 1), "policy_dz_mm_by_delta_N": mean,
           "policy_slope_mm_per_N": round(slope, 4), "expert_slope_mm_per_N": round(1000 / SERVO_STIFFNESS, 4),
           "expert_dz_mm_mean": round(float(np.mean(expert_dz)), 3),
           "expert_dz_against_press_slope_mm_per_N": round(float(np.polyfit(ef, expert_dz, 1)[0]), 4),
           # what the policy's training saw: the stroke's press and the servo's z (mean, std), and the
           # normaliser's std of the z action and of the two pads' fx
           "press_N_mean_std": [round(float(ef.mean()), 1), round(float(ef.std()), 1)],
           "expert_dz_mm_mean_std": [round(float(np.mean(expert_dz)), 2), round(float(np.std(expert_dz)), 2)],
           **_normaliser_stds(Path(a.policy), PRESS_CHANNELS)}
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res))
    print(json.dumps(res))


def _normaliser_stds(policy_dir: Path, press_channels) -> dict:
    """The saved preprocessor's normalisation std of the z action (mm) and of the press channels (N)."""
    from safetensors.numpy import load_file

    stats = {}
    for f in policy_dir.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"):
        stats.update(load_file(f))
    return {"action_z_std_mm": round(1000 * float(stats["action.std"][2]), 1),
            "tactile_press_channels_std_N": [round(float(stats["observation.tactile.std"][c]), 2)
                                             for c in press_channels]}


def cmd_grasp_height(a) -> None:
    """Where POLICY holds the eraser and how low it presses, with the flow's noise at 1 and at 0.5
    before frame 20 (``--early-noise``'s probe), beside the expert: over N held-out scenes, the
    median of TCP − eraser height while held at frames 22–29, the lowest TCP height in contact, the
    mean contact force and the failure classes (wipe tasks)."""
    import torch
    from bench_policy import failure_class

    from tacodata.policy.sim_adapter import load_sim_policy
    from tacodata.sim.deploy import eval_seeds
    from tacodata.sim.env import SimEnv
    from tacodata.sim.episodes import record_episode

    torch.set_num_threads(1)
    res = {}
    for mode in ("noise 1", "noise 0.5 before frame 20", "expert"):
        pol = None
        if mode != "expert":
            pol = load_sim_policy(a.policy, seed=0)
            if mode != "noise 1":
                _noise_before(pol.policy, 20, 0.5)
        rows = []
        with SimEnv(a.task, size=64, render=pol is not None) as env:
            for s in eval_seeds(0, a.episodes):
                env.reset(s)
                if pol is not None:
                    pol.reset()
                act = (lambda obs, pol=pol: np.asarray(pol.act(obs), np.float32)) if pol is not None else \
                    (lambda obs, env=env: env.expert_action())
                _, side, mets = record_episode(env, act, source="rollout", render=pol is not None)
                held = [m["tcp"][2] - m["object"][2] for m in mets[22:30] if m["grasped"]]
                f = [m["normal_force"] for m in mets if m["contact"]]
                z = [m["tcp"][2] for m in mets if m["contact"]]
                rows.append({"held_mm": 1000 * float(np.median(held)) if held else None,
                             "mean_force": float(np.mean(f)) if f else None,
                             "lowest_contact_z_mm": 1000 * float(min(z)) if z else None,
                             "class": failure_class(a.task, mets, side["outcome"] == "success")})

        def stat(key, rows=rows):
            v = [r[key] for r in rows if r[key] is not None]
            return [round(float(np.mean(v)), 1), round(float(np.std(v)), 1)]

        classes = {}
        for r in rows:
            classes[r["class"]] = classes.get(r["class"], 0) + 1
        res[mode] = {"tcp_above_eraser_mm": stat("held_mm"), "lowest_contact_tcp_z_mm": stat("lowest_contact_z_mm"),
                     "mean_contact_force_N": stat("mean_force"), "classes": classes}
        print(mode, json.dumps(res[mode]), flush=True)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"policy": a.policy, "episodes": a.episodes, **res}))


def cmd_reach(a) -> None:
    """Does POLICY aim its grasp at the object? Over N held-out scenes (``eval_seeds(0, N)``, each
    run with the policy's noise for that episode, as in an evaluation), at the frame its gripper
    command first passes 0.5: the TCP's x and y against the object's, as the least-squares slope
    of TCP on object position (1: it follows the object as the expert does, 0: it goes to one place
    whatever the scene), the mean offset TCP − object, the TCP's lowest height up to the close,
    and whether the object is lifted. POLICY
    ``expert``: the scripted expert."""
    import torch

    from tacodata.policy.sim_adapter import load_sim_policy
    from tacodata.sim.deploy import eval_seeds
    from tacodata.sim.env import SimEnv
    from tacodata.sim.episodes import lift_frame, record_episode

    torch.set_num_threads(1)
    pol = None if a.policy == "expert" else load_sim_policy(a.policy, seed=0)
    tcp, obj, lifted, close, low = [], [], [], [], []
    with SimEnv(a.task, size=64, render=pol is not None) as env:
        for s in eval_seeds(0, a.episodes):
            env.reset(s)
            grips = []
            if pol is not None:
                pol.reset()

            def act(obs, grips=grips):
                x = np.asarray(pol.act(obs) if pol is not None else env.expert_action(), dtype=np.float32)
                grips.append(float(x[6]))
                return x

            _, _, mets = record_episode(env, act, source="rollout", render=pol is not None)
            t = next((i for i, g in enumerate(grips) if g > 0.5), len(mets) - 1)
            tcp.append(np.asarray(mets[t]["tcp"][:2]))
            low.append(min(m["tcp"][2] for m in mets[:t + 1]))
            obj.append(np.asarray(mets[max(t - 1, 0)]["object"][:2]))
            lifted.append(lift_frame(mets) is not None)
            close.append(t)
    tcp, obj = np.array(tcp), np.array(obj)
    res = {"policy": a.policy, "episodes": a.episodes, "close_frame_mean": float(np.mean(close)),
           "lowest_tcp_z_mm": round(1000 * float(np.mean(low)), 1),
           "lowest_tcp_z_std_mm": round(1000 * float(np.std(low)), 1),
           "lifted": float(np.mean(lifted))}
    for i, axis in enumerate("xy"):
        slope = float(np.polyfit(obj[:, i], tcp[:, i], 1)[0])
        off = tcp[:, i] - obj[:, i]
        res[axis] = {"slope": round(slope, 3), "offset_mean_mm": round(1000 * float(off.mean()), 1),
                     "offset_std_mm": round(1000 * float(off.std()), 1),
                     "object_std_mm": round(1000 * float(obj[:, i].std()), 1)}
    print(json.dumps(res))
    if a.out:
        Path(a.out).write_text(json.dumps(res) + "\n")


def _policy_and_frames(policy: str, data, labels: bool):
    """(policy in eval mode, its pre- and post-processors, the FrameBank of ``data``): what the
    offline probes (labels, spread, fit) read a trained policy and a dataset's frames with."""
    import torch
    from lerobot.policies.factory import make_pre_post_processors

    from tacodata.policy.modeling_taco import TacoPolicy
    from tacodata.policy.training import FrameBank

    torch.set_num_threads(1)
    pol = TacoPolicy.from_pretrained(policy)
    pol.eval()
    pre, post = make_pre_post_processors(pol.config, pretrained_path=policy)
    bank = FrameBank(data, pol.config.image_size, pol.config.chunk_size, pol.config.tactile_history, labels)
    return pol, pre, post, bank


def cmd_labels(a) -> None:
    """How much the label moves POLICY's chunk on DATA's frames: with the same noise, the chunks at
    label 1, label 0 and the null label (w = 1), their mean squared differences and each one's error
    against the recorded actions (normalised units), per kind of episode and label."""
    import torch

    import tacodata.dataset as td

    ds = td.open(a.data)
    pol, pre, _, bank = _policy_and_frames(a.policy, ds, True)
    obs, extra = bank.batch(torch.arange(ds.num_frames))
    batch = pre(obs)
    noise = torch.randn(ds.num_frames, pol.config.chunk_size, pol.model.expert.action_dim,
                        generator=torch.Generator().manual_seed(0))
    chunk = {name: pol.predict_action_chunk(batch, label=y, guidance=1.0, noise=noise)
             for name, y in (("1", 1), ("0", 0), ("null", None))}
    kinds = np.concatenate([[_kind(r)] * (ds.episode_slice(e).stop - ds.episode_slice(e).start)
                            for e, r in enumerate(ds.episodes_sidecar.to_pylist())])
    y = extra["advantage"].numpy()
    for kind in dict.fromkeys(kinds):
        for lab in (0, 1):
            sel = torch.as_tensor((kinds == kind) & (y == lab))
            if not sel.any():
                continue

            def msd(u, v, sel=sel):
                return float(((u - v) ** 2)[sel].mean())

            print(f"{kind:9s} y={lab} frames {int(sel.sum()):5d}  |1-null|² {msd(chunk['1'], chunk['null']):.4f}  "
                  f"|0-null|² {msd(chunk['0'], chunk['null']):.4f}  error² 1 / 0 / null "
                  f"{msd(chunk['1'], batch['action']):.4f} / {msd(chunk['0'], batch['action']):.4f} / "
                  f"{msd(chunk['null'], batch['action']):.4f}")


def cmd_spread(a) -> None:
    """How widely each POLICY samples its actions where the grasp is decided: on DATA's first
    FRAMES frames of every episode (the approach), the std of the first 4 actions of the chunk over
    8 noise draws (label 1, the policy's guidance), in mm per frame for x, y, z. The approach is
    open loop (``reach``), so this spread is a random walk of the grasp point."""
    import torch

    import tacodata.dataset as td

    ds = td.open(a.data)
    for path in a.policies:
        pol, pre, post, bank = _policy_and_frames(path, ds, False)
        idx = torch.cat([torch.arange(ds.episode_slice(e).start, min(ds.episode_slice(e).start + a.frames,
                                                                       ds.episode_slice(e).stop))
                         for e in range(ds.num_episodes)])
        obs, _ = bank.batch(idx)
        batch = pre(obs)
        g = torch.Generator().manual_seed(0)
        draws = np.array([post(pol.predict_action_chunk(batch, label=1, noise=torch.randn(
            len(idx), pol.config.chunk_size, pol.model.expert.action_dim, generator=g))[:, :4]).numpy()
            for _ in range(8)])
        sd = 1000 * draws.std(0).mean((0, 1))
        print(f"{path}: spread x {sd[0]:.2f} y {sd[1]:.2f} z {sd[2]:.2f} mm/frame")


def cmd_fit(a) -> None:
    """Per episode of DATA: POLICY's sampled chunk (label 1, its guidance, seeded noise) against the
    recorded actions (mean squared error, normalised units), and the commanded z the recorded actions add
    up to (mm from the episode's start) at frames 27 and 31, the wipe's approach and press."""
    import torch

    import tacodata.dataset as td

    ds = td.open(a.data)
    pol, pre, _, bank = _policy_and_frames(a.policy, ds, False)
    acts = ds.column("action")
    g = torch.Generator().manual_seed(0)
    for e, r in enumerate(ds.episodes_sidecar.to_pylist()):
        sl = ds.episode_slice(e)
        obs, _ = bank.batch(torch.arange(sl.start, sl.stop))
        batch = pre(obs)
        noise = torch.randn(sl.stop - sl.start, pol.config.chunk_size, pol.model.expert.action_dim, generator=g)
        x = pol.predict_action_chunk(batch, label=1, noise=noise)
        valid = (~obs["action_is_pad"]).float()[..., None]
        mse = float((((x - batch["action"]) ** 2) * valid).sum() / (valid.sum() * x.shape[-1]))
        z = 1000 * np.cumsum(acts[sl][:, 2])
        depth = " ".join(f"z@{t} {z[t]:.0f}" for t in (27, 31) if t < len(z))
        print(f"{e:3d} {r['source']:8s} {r['outcome']:8s} frames {sl.stop - sl.start:3d}  mse {mse:.3f}  "
              f"commanded {depth} mm")


def cmd_byparam(a) -> None:
    for f in a.evals:
        pe = json.loads(Path(f).read_text())["per_episode"]
        k = np.array([hidden(a.task, r["seed"]) for r in pe])
        edges = np.quantile(k, [0, 0.25, 0.5, 0.75, 1])
        cells = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = [r for r, x in zip(pe, k, strict=True) if lo <= x <= hi]
            g = [r["mean_contact_force"] for r in sel if r.get("contact_frames")]
            cells.append(f"{lo:.4g}-{hi:.4g}: {sum(r['outcome'] == 'success' for r in sel)}/{len(sel)}, "
                         f"{np.mean(g) if g else 0:.0f} N")
        print(f, " | ".join(cells))


def cmd_corrections(a) -> None:
    """Re-simulate every correction of ITER/train from its anchor and seed (the sim generator's
    draws: offset, then per-frame noise) and report what it does: the expert's catch-up at the
    anchor, the share of the mark it erases, its peak normal force; then the IDVM's action labels
    against the commanded ones on ITER/kept."""
    import tacodata.dataset as td
    from tacodata.backends.sim import SimGenerator
    from tacodata.sim.env import restore_frame

    it = Path(a.iter)
    anc, train = td.open(it / "anchored"), td.open(it / "train")
    gen = SimGenerator(retry=a.retry)
    if a.offset_std:
        gen.offset_std = np.array(a.offset_std)
    keep, erasing, rows = [], 0, train.episodes_sidecar.to_pylist()
    print("anchor  catch-up mm  erased at anchor → end  peak force N")
    for r in rows:
        if r["source"] != "imagined":
            keep.append(r["episode_index"])
            continue
        env = restore_frame(anc, int(anc.from_index[r["parent_episode"]]) + int(r["anchor_frame"]), render=False)
        acts, mets = gen.run(env, r["seed"], a.horizon, lambda e: e.metrics())
        env.close()
        e0, e1 = mets[0]["erased"], mets[-1]["erased"]
        peak = max(m["normal_force"] for m in mets[1:])
        catch_up = 1000 * np.linalg.norm(acts[0][:3])
        print(f"{r['anchor_frame']:6d}  {catch_up:11.1f}  {e0:.2f} → {e1:.2f}  {peak:12.1f}")
        if e1 - e0 >= 0.5:
            keep.append(r["episode_index"])
            erasing += 1
    n = sum(r["source"] == "imagined" for r in rows)
    print(f"{erasing} of {n} corrections erase at least half the mark in their {a.horizon} frames")
    kept = td.open(it / "kept")
    if "action.commanded" in kept.features:
        idvm, cmd = kept.column("action"), kept.column("action.commanded")
        first = kept.from_index
        print(f"kept: IDVM action error x/y/z {np.round(1000 * np.abs(idvm[:, :3] - cmd[:, :3]).mean(0), 1)} mm, "
              f"commanded |motion| {np.round(1000 * np.abs(cmd[:, :3]).mean(0), 1)} mm; first frame dz: IDVM "
              f"{1000 * idvm[first, 2].mean():.1f} mm, commanded {1000 * cmd[first, 2].mean():.1f} mm")
    if a.subset:
        td.select_episodes(train, keep, a.subset, stage="subset")
        print(f"{a.subset}: the real episodes and the {erasing} erasing corrections")


def cmd_grasps(a) -> None:
    """Re-simulate every correction of ITER/train anchored before the grasp's close, from its
    anchor and seed, with the sim generator as it is and aimed (``sim:aim``): where the gripper
    closes (x/y from the object, mm) and how far the object is lifted by the segment's end."""
    import tacodata.dataset as td
    from tacodata.backends.sim import SimGenerator
    from tacodata.sim.env import restore_frame

    it = Path(a.iter)
    anc, train = td.open(it / "anchored"), td.open(it / "train")
    gens = {"plain": SimGenerator(), "aim": SimGenerator("aim")}
    print("anchor   plain: close frame, x/y mm, lift mm   aimed: close frame, x/y mm, lift mm")
    errors = {name: [] for name in gens}
    for r in train.episodes_sidecar.to_pylist():
        if r["source"] != "imagined":
            continue
        env = restore_frame(anc, int(anc.from_index[r["parent_episode"]]) + int(r["anchor_frame"]), render=False)
        if r["anchor_frame"] >= env.grasp_frames()[1] - 1:   # anchored at or after the close: nothing to aim
            env.close()
            continue
        state, line = env.get_state(), f"{r['anchor_frame']:6d}"
        for name, gen in gens.items():
            env.set_state(state)
            acts, mets = gen.run(env, r["seed"], a.horizon, lambda e: e.metrics())
            t = next((i for i, x in enumerate(acts) if x[6] > 0.5), None)
            if t is None:
                line += f"   {name}: no close in {a.horizon} frames"
                continue
            err = 1000 * float(np.linalg.norm(mets[t]["tcp"][:2] - mets[t]["object"][:2]))
            errors[name].append(err)
            line += f"   {t:5d} {err:6.1f} {1000 * (mets[-1]['object'][2] - mets[0]['object'][2]):6.1f}"
        env.close()
        print(line)
    for name, e in errors.items():
        if e:
            print(f"{name}: {len(e)} closes, x/y from the object {min(e):.1f}–{max(e):.1f} mm "
                  f"(median {np.median(e):.1f})")


def cmd_anchors(a) -> None:
    from scipy.ndimage import median_filter

    import tacodata.dataset as td
    from tacodata.stages.anchor import candidate_set

    for path in a.progress:
        ds = td.open(path)
        p, ep = ds.column("progress_pred"), ds.column("episode_index")
        fails = [r for r in ds.episodes_sidecar.to_pylist() if r["outcome"] == "failure"]
        print(path)
        rules = [(int(w), float(e)) for w, e in (r.split(":") for r in a.rule)] if a.rule else \
            [(3, 0.01), (5, 0.01), (5, 0.0), (5, -0.02), (7, 0.0), (7, 0.01)]
        for width in a.median or (1, 3, 5, 7):
            for window, eps in rules:
                err = []
                for r in fails:
                    pe = p[ep == r["episode_index"]]
                    pe = median_filter(pe, size=width, mode="nearest") if width > 1 else pe
                    c = candidate_set(pe, window, eps)
                    err.append(int(c[0]) - r["eval_failure_onset"] if len(c) else None)
                got = [e for e in err if e is not None]
                print(f"  median {width} Δ {window} ε {eps}: mean t* − onset "
                      f"{np.mean(got) if got else float('nan'):.1f}, within 3 frames "
                      f"{sum(abs(e) <= 3 for e in got)}/{len(err)}, no anchor {len(err) - len(got)}")


def cmd_bounds(a) -> None:
    from collections import Counter

    import tacodata.dataset as td
    from tacodata.stages import STAGES
    from tacodata.stages.calibrate import calibrate
    from tacodata.stages.filter import tactile_reason

    def verdicts(cands, bounds) -> Counter:
        tac, c = cands.column("observation.tactile"), Counter()
        for e in range(cands.num_episodes):
            r = tactile_reason(tac[cands.episode_slice(e)], bounds)
            c["pass" if r is None else " ".join(str(r).split(" ")[:2])] += 1
        return c

    for run in map(Path, a.run):
        base, ann, rollouts = json.loads((run / "base/bounds.json").read_text()), td.open(run / "base/annotated"), []
        kw = STAGES["calibrate"].kwargs(json.loads((run / "recipe.json").read_text())["calibrate"])
        for k in (1, 2):
            it = run / f"iter-{k}"
            if not (it / "source").exists():
                break
            rollouts.append(td.open(it / "source"))
            if not (it / "candidates").exists():
                continue
            cands = td.open(it / "candidates")
            n = cands.num_episodes
            # the run's own recalibrated bounds when it has them (runs since session 11), else made here
            again = (json.loads((it / "bounds.json").read_text()) if (it / "bounds.json").exists()
                     else calibrate(ann, also=tuple(rollouts), **kw))
            b, u = verdicts(cands, base), verdicts(cands, again)
            print(f"{run} iter {k}: {n} candidates; annotated-set bounds pass {b['pass']} ({b['pass'] / n:.0%}); "
                  f"+ rollouts 1..{k} pass {u['pass']} ({u['pass'] / n:.0%}); first failing then: "
                  f"{[kv for kv in u.most_common(4) if kv[0] != 'pass']}")


def cmd_label_error(a) -> None:
    """Where the kept corrections' action labels differ from the commanded actions (mm, x / y / z):
    the anchor frame apart from the rest, the mean label and command at the anchor frame (signed),
    and the label error summed over frames 1..H (where the labels say the arm ends up)."""
    import tacodata.dataset as td

    for it in a.iter:
        kept = td.open(Path(it) / "kept")
        act, cmd = (1000 * np.asarray(kept.column(c), float)[:, :3] for c in ("action", "action.commanded"))
        first = np.asarray(kept.column("frame_index")) == 0
        err = np.abs(act - cmd)
        summed = [np.linalg.norm((act - cmd)[kept.episode_slice(e)][1:].sum(0)[:2]) for e in range(kept.num_episodes)]
        print(f"{it}: {kept.num_episodes} corrections; error at the anchor frame {np.round(err[first].mean(0), 1)}, "
              f"after it {np.round(err[~first].mean(0), 1)}; at the anchor frame mean label "
              f"{np.round(act[first].mean(0), 1)}, command {np.round(cmd[first].mean(0), 1)}; x/y error summed over "
              f"frames 1..H median {np.median(summed):.1f} mm")


def cmd_idvm_error(a) -> None:
    import tacodata.dataset as td
    from tacodata.backends import resolve
    from tacodata.stages.progress import progress

    kept = td.open(Path(a.iter) / "kept")
    cmd = kept.column("action.commanded")
    out = Path(a.out)
    for i, model in enumerate(a.model):
        d = out / f"pred-{i}"
        ds = td.open(d) if d.exists() else progress(kept, resolve(f"idvm:{model}"), out=d)
        pred = ds.column("action_pred")
        err = 1000 * np.abs(pred[:, :3] - cmd[:, :3]).mean(0)
        # a binary hand (insert_grip's) opens on any command at or below 0.5
        closed = cmd[:, 6] > 0.5
        opened = int((pred[closed, 6] <= 0.5).sum())
        print(f"{model}: action error x/y/z {np.round(err, 1)} mm per frame on {kept.num_episodes} corrections "
              f"(commanded |motion| {np.round(1000 * np.abs(cmd[:, :3]).mean(0), 1)} mm); gripper error "
              f"{np.abs(pred[:, 6] - cmd[:, 6]).mean():.3f}, labelled <= 0.5 on {opened} of {int(closed.sum())} "
              f"frames commanded closed")


def cmd_idvm_size(a) -> None:
    """The IDVM's action error on ITER's kept corrections when its frames are larger: the
    annotated set is simulated again at each SIZE (the same scenes: the bench's data seed), an IDVM
    is trained on it at that size (one or two frames), and every kept correction is re-simulated
    from its anchor and seed at that size and labelled. The re-simulated commanded actions must
    equal the recorded ones, or the comparison is void."""
    import subprocess
    from collections import defaultdict

    import tacodata.dataset as td
    from tacodata.models.idvm import load_checkpoint, predict_arrays
    from tacodata.sim.env import restore_frame

    it, out = Path(a.iter), Path(a.out)
    anc, kept = td.open(it / "anchored"), td.open(it / "kept")
    task = json.loads(anc.sidecar_path("sim.json").read_text())["task"]
    rows = kept.episodes_sidecar.to_pylist()
    cmd_all = kept.column("action.commanded")
    video_info = anc.features[anc.camera_keys[0]].get("info")   # the codec settings the loop's videos have
    gen = _imagined_with(kept)   # the loop's own generator (its spread, sim:retry), or the check below fails
    cli = [sys.executable, "-m", "tacodata.cli"]
    for size in a.sizes:
        ann, model = out / f"annotated-{size}", out / f"idvm-{size}-f{a.frames}"
        if not ann.exists():
            subprocess.run([*cli, "sim", task, "-o", str(out / f"raw-{size}"), "--demos", str(a.demos),
                            "--rollouts", str(a.annotated), "--seed", str(a.data_seed), "--size", str(size)],
                           check=True)
            subprocess.run([*cli, "annotate", str(out / f"raw-{size}"), "-o", str(ann), "--subtasks", "2"], check=True)
        if not model.exists():
            subprocess.run([*cli, "idvm", "train", str(ann), "-o", str(model), "--steps", str(a.steps), "--batch-size",
                            "32", "--image-size", str(size), "--frames", str(a.frames), "--seed", str(a.seed)],
                           check=True)
        net, _ = load_checkpoint(model)
        err, motion = [], []
        by_anchor = defaultdict(list)   # the corrections of one anchor share one restored frame
        for i, r in enumerate(rows):
            by_anchor[int(anc.from_index[r["parent_episode"]]) + int(r["anchor_frame"])].append(i)
        for frame, members in by_anchor.items():
            env = restore_frame(anc, frame, size=size)
            state = env.get_state()
            for i in members:
                env.set_state(state)
                sl = kept.episode_slice(i)
                acts, seen = gen.run(env, rows[i]["seed"], sl.stop - sl.start - 1,
                                     lambda e: (e.render(), e.tactile()))
                cmd = cmd_all[sl]
                if not np.allclose(np.array(acts, np.float32), cmd, atol=1e-5):
                    raise SystemExit(f"correction {i}: the re-simulated actions differ from the recorded ones")
                frames, tactile = (np.stack(x) for x in zip(*seen, strict=True))
                frames = frames.astype(np.uint8)
                if a.round_trip:   # what training sees: the frames through the dataset's video codec
                    frames = _codec_round_trip(frames, anc.fps, out / "round-trip.mp4", video_info)
                pred, _ = predict_arrays(net, frames, tactile.astype(np.float32))
                err.append(np.abs(pred[:, :3] - cmd[:, :3]))
                motion.append(np.abs(cmd[:, :3]))
            env.close()
        e, m = np.concatenate(err), np.concatenate(motion)
        first = np.concatenate([x[:1] for x in err])
        print(f"{size} px, {a.frames} frame(s){', codec round trip' if a.round_trip else ''}: at the anchor frame "
              f"{np.round(1000 * first.mean(0), 1)} mm, at the others "
              f"{np.round(1000 * np.concatenate([x[1:] for x in err]).mean(0), 1)} mm")
        print(f"{size} px, {a.frames} frame(s): IDVM action error x/y/z {np.round(1000 * e.mean(0), 1)} mm per frame "
              f"on {len(rows)} corrections (commanded |motion| {np.round(1000 * m.mean(0), 1)} mm)", flush=True)


def _codec_round_trip(frames: np.ndarray, fps: int, path: Path, video_info: dict | None) -> np.ndarray:
    """``frames`` encoded with a dataset's video settings (``info`` of its camera feature) and decoded again."""
    from tacodata.dataset.video import VideoWriter, decode_range

    w = VideoWriter(path, fps, frames.shape[2], frames.shape[1], video_info)
    start, stop = w.write(frames)
    w.close()
    return decode_range(path, start, stop, fps)


def _ridge_loeo(feats, y, groups, lam: float = 1.0):
    """Leave-one-group-out ridge predictions of ``y`` from standardised ``feats`` (and a bias)."""
    pred = np.zeros_like(y)
    for g in np.unique(groups):
        tr, te = groups != g, groups == g
        mu, sd = feats[tr].mean(0), feats[tr].std(0) + 1e-9
        a = np.c_[(feats[tr] - mu) / sd, np.ones(tr.sum())]
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ y[tr])
        pred[te] = np.c_[(feats[te] - mu) / sd, np.ones(te.sum())] @ w
    return pred


def _cos(u, v):
    return (u * v).sum(-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1) + 1e-12)


def cmd_jam_offset(a) -> None:
    import tacodata.dataset as td
    from tacodata.sim.env import restore_frame
    from tacodata.sim.tasks.insert import INSERT_DEPTH

    groups, offs, tacs, states, corr = [], [], [], [], []
    for it in a.iter:
        anc = td.open(Path(it) / "anchored")
        tac, st = np.asarray(anc.column("observation.tactile")), np.asarray(anc.column("observation.state"))
        for e, r in enumerate(anc.episodes_sidecar.to_pylist()):
            if r["source"] != "rollout" or r["outcome"] != "failure" or r["eval_failure_onset"] < 0:
                continue
            s0 = int(anc.from_index[e])
            for f in range(r["eval_failure_onset"], int(anc.lengths[e])):
                env = restore_frame(anc, s0 + f, render=False)
                m = env.metrics()
                env.close()
                if m["contact"] and m["peg_bottom"] >= INSERT_DEPTH + m["hole_z"]:   # jammed: touching, not in
                    groups.append(f"{it}:{e}")
                    offs.append(1000 * (m["hole"] - m["object"][:2]))
                    tacs.append(tac[s0 + f])
                    states.append(st[s0 + f])
        kept = Path(it) / "kept"
        if td.is_dataset(kept) and "action.commanded" in td.open(kept).features:
            k = td.open(kept)
            lab, cmd = np.asarray(k.column("action"), float), np.asarray(k.column("action.commanded"), float)
            for i, r in enumerate(k.episodes_sidecar.to_pylist()):
                at = int(anc.from_index[r["parent_episode"]]) + int(r["anchor_frame"])
                env = restore_frame(anc, at, render=False)
                m = env.metrics()
                env.close()
                sl, off = k.episode_slice(i), m["hole"] - m["object"][:2]
                corr.append((_cos(lab[sl, :2].sum(0), off), _cos(cmd[sl, :2].sum(0), off), 1000 * np.linalg.norm(off)))
    g, y = np.array(groups), np.array(offs)
    tac, st = np.array(tacs), np.array(states)
    doc = {"jammed_frames": len(y), "episodes": len(set(groups)),
           "offset_mm_median": float(np.median(np.linalg.norm(y, axis=1))), "predictors": {}}
    print(f"{len(y)} jammed frames of {doc['episodes']} failed rollouts; hole offset median "
          f"{doc['offset_mm_median']:.1f} mm (std x {y[:, 0].std():.1f}, y {y[:, 1].std():.1f})")
    for name, feats in (("tactile", tac), ("state", st), ("tactile + state", np.c_[tac, st])):
        pred = _ridge_loeo(feats, y, g)
        r2 = 1 - ((y - pred) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)
        ep = np.array([_cos(pred[g == e].mean(0), y[g == e].mean(0)) for e in np.unique(g)])
        c = _cos(pred, y)
        doc["predictors"][name] = {"r2_x": float(r2[0]), "r2_y": float(r2[1]), "frames_toward": float(np.mean(c > 0)),
                                   "median_cos": float(np.median(c)), "episodes_toward": float(np.mean(ep > 0))}
        print(f"  {name:16s} R² x {r2[0]:+.2f} y {r2[1]:+.2f}; the predicted offset points at the hole on "
              f"{np.mean(c > 0):.0%} of frames (median cos {np.median(c):+.2f}), {np.mean(ep > 0):.0%} of episodes")
    if corr:
        cl, cc, om = (np.array(x) for x in zip(*corr, strict=True))
        doc["corrections"] = {"n": len(cl), "labelled_toward": float(np.mean(cl > 0)),
                              "commanded_toward": float(np.mean(cc > 0)), "offset_mm_median": float(np.median(om))}
        print(f"{len(cl)} kept corrections, {np.median(om):.1f} mm from the hole at the anchor: the x/y move of "
              f"their action labels points at it in {np.mean(cl > 0):.0%} (median cos {np.median(cl):+.2f}), "
              f"the commanded one in {np.mean(cc > 0):.0%} (median cos {np.median(cc):+.2f})")
    if a.out:
        Path(a.out).write_text(json.dumps(doc, indent=2))


def cmd_candidates(a) -> None:
    from scipy.stats import mannwhitneyu

    import tacodata.dataset as td

    def auc(x, ok):
        return mannwhitneyu(x[ok], x[~ok]).statistic / (ok.sum() * (~ok).sum())

    every, ends = [], []
    for it in a.iter:
        anc, cands, kept = (td.open(Path(it) / n) for n in ("anchored", "candidates", "kept"))
        chosen = {(r["parent_episode"], r["anchor_frame"], r["seed"]) for r in kept.episodes_sidecar.to_pylist()}
        p = np.asarray(cands.column("progress_pred"))
        side = cands.episodes_sidecar.to_pylist()
        rows = [(ok, r["gain"], p[cands.episode_slice(i)][-1],
                 (r["parent_episode"], r["anchor_frame"], r["seed"]) in chosen)
                for i, (r, ok) in enumerate(zip(side, _ends_inserted(anc, cands), strict=True))]
        rr = np.array(rows, float)
        ok, k = rr[:, 0] > 0, rr[:, 3] > 0
        print(f"{it}: {len(rr)} candidates, {ok.mean():.0%} end inserted; the {k.sum()} kept {ok[k].mean():.0%}, "
              f"the rest {ok[~k].mean():.0%}; AUC of the gain {auc(rr[:, 1], ok):.2f}, "
              f"of the last p̂ {auc(rr[:, 2], ok):.2f}")
        every.append(rr)
        if a.features:
            ends.append(_last_frames(it, cands, p))
    rr = np.concatenate(every)
    if a.features:
        ins = rr[:, 0] > 0
        print(f"AUC, all {len(rr)}: the gain {auc(rr[:, 1], ins):.2f}, the last p̂ {auc(rr[:, 2], ins):.2f}")
        _feature_aucs(ins, ends, auc)
    ok, k = rr[:, 0] > 0, rr[:, 3] > 0
    print(f"all: {len(rr)} candidates, {ok.mean():.0%} end inserted; the {k.sum()} kept {ok[k].mean():.0%}")
    for name, col, cuts in (("gain", 1, (0.1, 0.2, 0.3)), ("last p̂", 2, (0.5, 0.7, 0.9))):
        print(f"  kept with {name} ≥ " + ", ".join(f"{c}: {int((k & (rr[:, col] >= c)).sum())} "
                                                 f"({ok[k & (rr[:, col] >= c)].mean():.0%} inserted)" for c in cuts))


def _last_frames(it, cands, p) -> dict:
    """Each candidate's end: the mean of U's last 3 and last 5 p̂, and at its last frame the tactile
    reading, joint state and TCP height; and its parent rollout (the group a fit leaves out)."""
    from tacodata.robot import fk

    st = np.asarray(cands.column("observation.state"), float)
    tac = np.asarray(cands.column("observation.tactile"), float)
    out = {k: [] for k in ("mean3", "mean5", "tcp_z", "tactile", "state", "group")}
    for i, r in enumerate(cands.episodes_sidecar.to_pylist()):
        sl = cands.episode_slice(i)
        out["mean3"].append(p[sl][-3:].mean())
        out["mean5"].append(p[sl][-5:].mean())
        out["tcp_z"].append(fk(st[sl.stop - 1])[2, 3])
        out["tactile"].append(tac[sl.stop - 1])
        out["state"].append(st[sl.stop - 1])
        out["group"].append(f"{it}:{r['parent_episode']}")
    return out


def _feature_aucs(ok, ends, auc) -> None:
    """How well other last-frame scores than U's tell the candidates that insert: smoothed p̂, the
    arm's height, and ridge fits on tactile / state, leaving one parent rollout out."""
    cat = {k: np.concatenate([np.asarray(e[k]) for e in ends]) for k in ends[0]}
    print(f"  mean of the last 3 p̂ {auc(cat['mean3'], ok):.2f}, of the last 5 "
          f"{auc(cat['mean5'], ok):.2f}; -TCP height {auc(-cat['tcp_z'], ok):.2f}")
    for name, feats in (("tactile", cat["tactile"]), ("state", cat["state"]),
                        ("tactile + state", np.c_[cat["tactile"], cat["state"]])):
        pred = _ridge_loeo(feats, ok.astype(float), cat["group"])
        print(f"  ridge on the last frame's {name}, one parent rollout left out: AUC {auc(pred, ok):.2f}")


def cmd_grip_dips(a) -> None:
    """Where a tactile π₀ opens the hand after its close, and what its tactile input looks like there."""
    from collections import Counter

    from bench_policy import failure_class

    import tacodata.dataset as td
    from tacodata.policy.sim_adapter import load_sim_policy
    from tacodata.sim.deploy import eval_seeds
    from tacodata.sim.env import SimEnv
    from tacodata.sim.episodes import record_episode

    pol = load_sim_policy(a.policy, seed=0)
    if a.clip is not None:
        pol.config.tactile_clip = None if a.clip == "none" else float(a.clip)
    clip = pol.config.tactile_clip
    pre = pol.pre
    frame_z = []

    def wrapped(batch):                  # the normalised input before the policy's own clip
        out = pre(batch)
        frame_z.append(out["observation.tactile"][0].detach().cpu().numpy().copy())
        return out

    pol.pre = wrapped
    demo = td.open(a.demos).column("observation.tactile").astype(np.float64)
    zs = []
    with SimEnv(a.task, size=64, render=True) as env:
        for s in eval_seeds(0, a.episodes):
            env.reset(s)
            pol.reset()
            frame_z.clear()
            cols, side, mets = record_episode(env, pol.act, source="rollout")
            g = np.asarray(cols["action"])[:, 6]
            z = np.abs(np.stack(frame_z))            # (T, 12), the policy's normalised tactile input
            close = int(np.argmax(g > 0.5)) if (g > 0.5).any() else len(g)
            dips = [t for t in range(close, len(g)) if g[t] <= 0.5]
            contact = [t for t, m in enumerate(mets) if m["contact"]]
            ok = side["outcome"] == "success"
            before = z[close:contact[0]] if contact and contact[0] > close else None
            zs.append({"seed": s, "outcome": side["outcome"], "class": failure_class(a.task, mets, ok),
                       "close": close, "dips": dips, "first_contact": contact[0] if contact else None,
                       "zmax_dip": float(z[dips].max()) if dips else None,
                       "zmax_closed": float(z[close:].max()) if close < len(g) else None,
                       "zmax_before_contact": float(before.max()) if before is not None else None})
    print(f"demos' tactile range per channel (N, N·m): min {np.round(demo.min(0), 1)} max {np.round(demo.max(0), 1)}")
    for r in zs:
        print(r)
    dipped = [r for r in zs if r["dips"]]
    before = [r["zmax_before_contact"] for r in zs if r["zmax_before_contact"] is not None]
    print(json.dumps({
        "episodes": a.episodes, "clip": clip, "success": sum(r["outcome"] == "success" for r in zs) / a.episodes,
        "classes": dict(Counter(r["class"] for r in zs)), "episodes_with_a_dip": len(dipped),
        "first_dip_minus_first_contact": [r["dips"][0] - r["first_contact"] for r in dipped
                                          if r["first_contact"] is not None],
        "zmax_at_dips_median": float(np.median([r["zmax_dip"] for r in dipped])) if dipped else None,
        "zmax_before_contact_median": float(np.median(before)) if before else None}))
    if a.out:
        Path(a.out).write_text(json.dumps(zs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sim")
    s.add_argument("task")
    s.add_argument("--n", type=int, default=12)
    s.add_argument("--seed", type=int, default=7)
    b = sub.add_parser("base")
    b.add_argument("task")
    b.add_argument("out")
    b.add_argument("--demos", type=int, default=6)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--steps", type=int, default=1500)
    b.add_argument("--episodes", type=int, default=30)
    b.add_argument("--no-tactile", action="store_true")
    b.add_argument("--data", default=None, help="train on this labelled dataset (e.g. a loop's base/demos) instead")
    b.add_argument("--option", action="append", default=[], help="a TacoConfig field, K=V (a number, true, false)")
    p = sub.add_parser("post")
    p.add_argument("data")
    p.add_argument("init")
    p.add_argument("out")
    p.add_argument("--task", default="wipe_whiteboard_spring")
    p.add_argument("--drop", action="append", default=[], choices=("annotated", "imagined", "policy"),
                   help="leave out every episode of this kind (repeatable)")
    p.add_argument("--drop-failures", action="append", default=[], choices=("annotated", "policy"),
                   help="leave out the failed episodes of this kind (repeatable)")
    p.add_argument("--ratio", type=float, default=None, metavar="N",
                   help="keep whole corrections (seeded by --seed) while their frames are <= N x the rollouts' frames")
    p.add_argument("--anchors", default=None, metavar="LO:HI",
                   help="keep only the corrections whose anchor frame is in [LO, HI)")
    p.add_argument("--oracle-onset", action="store_true",
                   help="label failed policy rollouts at the simulator's onset (eval_failure_onset), not t*")
    p.add_argument("--inserted-only", default=None, metavar="ITER",
                   help="insert only: leave out the corrections of ITER/kept that do not end inserted when "
                        "re-simulated (a diagnostic the simulator allows, not a method)")
    p.add_argument("--labels-one", action="store_true", help="every advantage label set to 1")
    p.add_argument("--failures-zero", action="store_true",
                   help="y = 0 on every frame of a failed policy rollout (not only from t* on)")
    p.add_argument("--binary-grip", type=float, default=None, metavar="THRESHOLD",
                   help="the policy rollouts' grip action set to what a binary hand with this threshold executed")
    p.add_argument("--bc", action="store_true", help="use_advantage off")
    p.add_argument("--option", action="append", default=[], help="a TacoConfig field, K=V (a number, true, false)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--episodes", type=int, default=100)
    e = sub.add_parser("eval")
    e.add_argument("task")
    e.add_argument("policy")
    e.add_argument("out")
    e.add_argument("--episodes", type=int, default=30)
    e.add_argument("--guidance", type=float, default=None)
    e.add_argument("--noise-scale", type=float, default=None,
                   help="the flow's starting noise std (TacoConfig.noise_scale)")
    e.add_argument("--n-action-steps", type=int, default=None,
                   help="actions of each sampled chunk executed before re-planning (TacoConfig.n_action_steps; "
                        "trained: 4)")
    e.add_argument("--contact-steps", type=int, default=None,
                   help="re-plan at most every K actions while the fingertips press (above --contact-force)")
    e.add_argument("--contact-noise-scale", type=float, default=None,
                   help="the flow's starting noise std at chunks sampled while the fingertips press "
                        "(TacoConfig.contact_noise_scale; elsewhere --noise-scale)")
    e.add_argument("--drop-tactile", action="store_true",
                   help="a probe: the tactile features c_f left out of every chunk (what tactile dropout trains "
                        "for); the press still times --contact-steps")
    e.add_argument("--early-noise", default=None, metavar="FRAME:SCALE",
                   help="a probe: chunks sampled before episode frame FRAME start from noise of std SCALE "
                        "(e.g. 20:0.5, the expert's lift is at frame 20 of 45)")
    e.add_argument("--contact-force", type=float, default=None,
                   help="N of press (left + right pad force along the finger) that counts as contact "
                        "(default: the policy's contact_force, 3 N, the servo expert's CONTACT_FORCE)")
    t = sub.add_parser("trace")
    t.add_argument("task")
    t.add_argument("policy")
    t.add_argument("--episode", type=int, default=0)
    gh = sub.add_parser("grasp-height")
    gh.add_argument("task")
    gh.add_argument("policy")
    gh.add_argument("--episodes", type=int, default=60)
    gh.add_argument("--out", default=None, help="also write the result here (JSON)")
    sv = sub.add_parser("servo")
    sv.add_argument("task")
    sv.add_argument("policy")
    sv.add_argument("--episodes", type=int, default=20)
    sv.add_argument("--deltas", default="-10,0,10", help="N added to the press (comma-separated)")
    sv.add_argument("--guidance", type=float, default=None)
    sv.add_argument("--constant-history", action="store_true",
                    help="the policy sees the probed frame alone (its whole tactile history that frame's)")
    sv.add_argument("--out", default=None, help="also write the result here (JSON)")
    r = sub.add_parser("reach")
    r.add_argument("task")
    r.add_argument("policy", help="a policy directory, or expert")
    r.add_argument("--episodes", type=int, default=40)
    r.add_argument("--out", default=None, help="also write the result here (JSON)")
    gd = sub.add_parser("grip-dips")
    gd.add_argument("task")
    gd.add_argument("policy")
    gd.add_argument("demos", help="the policy's training data (for the tactile range)")
    gd.add_argument("--episodes", type=int, default=40)
    gd.add_argument("--clip", default=None, help="the policy's tactile_clip K (a number, or none) instead of its own")
    gd.add_argument("--out", default=None)
    lb = sub.add_parser("labels")
    lb.add_argument("policy")
    lb.add_argument("data")
    sp = sub.add_parser("spread")
    sp.add_argument("data")
    sp.add_argument("policies", nargs="+")
    sp.add_argument("--frames", type=int, default=16)
    f = sub.add_parser("fit")
    f.add_argument("policy")
    f.add_argument("data")
    q = sub.add_parser("byparam")
    q.add_argument("task")
    q.add_argument("evals", nargs="+")
    n = sub.add_parser("anchors")
    n.add_argument("progress", nargs="+")
    n.add_argument("--rule", action="append", default=[], metavar="Δ:ε", help="a stall rule (default: six of them)")
    n.add_argument("--median", action="append", type=int, default=[], help="a median filter width (default 1, 3, 5, 7)")
    c = sub.add_parser("corrections")
    c.add_argument("iter", help="a loop iteration directory (ITER/anchored, ITER/train, ITER/kept)")
    c.add_argument("--horizon", type=int, default=12)
    c.add_argument("--offset-std", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="the generator's offset std (m) the corrections were made with (default: its own)")
    c.add_argument("--subset", default=None, help="write the real episodes plus the erasing corrections here")
    c.add_argument("--retry", action="store_true", help="re-simulate with the generator's retry (the expert re-timed)")
    gr = sub.add_parser("grasps")
    gr.add_argument("iter", help="a loop iteration directory (ITER/anchored, ITER/train)")
    gr.add_argument("--horizon", type=int, default=12)
    bo = sub.add_parser("bounds")
    bo.add_argument("run", nargs="+", help="loop directories (RUN/base/bounds.json, RUN/iter-k/candidates)")
    isz = sub.add_parser("idvm-size")
    isz.add_argument("iter")
    isz.add_argument("out")
    isz.add_argument("sizes", type=int, nargs="+")
    isz.add_argument("--frames", type=int, default=1)
    isz.add_argument("--steps", type=int, default=300)
    isz.add_argument("--seed", type=int, default=0, help="the IDVM's training seed")
    isz.add_argument("--data-seed", type=int, default=0, help="the annotated set's simulation seed")
    isz.add_argument("--demos", type=int, default=6)
    isz.add_argument("--annotated", type=int, default=12)
    isz.add_argument("--round-trip", action="store_true",
                     help="label the re-simulated frames after the video codec's encode and decode (what training saw)")
    le = sub.add_parser("label-error")
    le.add_argument("iter", nargs="+", help="loop iteration directories whose kept corrections carry action.commanded")
    ie = sub.add_parser("idvm-error")
    ie.add_argument("iter", help="a loop iteration directory whose kept corrections carry action.commanded")
    ie.add_argument("out", help="where the models' predictions are written")
    ie.add_argument("model", nargs="+", help="IDVM checkpoint directories")
    jo = sub.add_parser("jam-offset")
    jo.add_argument("iter", nargs="+", help="insert loop iteration directories (ITER/anchored, ITER/kept)")
    jo.add_argument("--out", default=None, help="also write the result here (JSON)")
    ca = sub.add_parser("candidates")
    ca.add_argument("iter", nargs="+", help="insert loop iteration directories (anchored, candidates, kept)")
    ca.add_argument("--features", action="store_true",
                    help="also the AUC of other last-frame scores (smoothed p̂, TCP height, ridge on tactile / state)")
    ce = sub.add_parser("ceiling")
    ce.add_argument("evals", nargs="+", help="eval.json files with per_episode classes (evaluate_breakdown's)")
    ce.add_argument("--expert", type=float, default=0.971, help="the expert's mean task score on the task")
    hz = sub.add_parser("horizon")
    hz.add_argument("iter", nargs="+", help="insert loop iteration directories (anchored, candidates)")
    hz.add_argument("--horizons", type=lambda v: [int(x) for x in v.split(",")], default=[12, 24, 36],
                    help="comma-separated horizons H to re-simulate each candidate for (default 12,24,36)")
    a = ap.parse_args()
    {"bounds": cmd_bounds, "horizon": cmd_horizon, "jam-offset": cmd_jam_offset, "candidates": cmd_candidates,
     "grip-dips": cmd_grip_dips, "idvm-error": cmd_idvm_error, "idvm-size": cmd_idvm_size,
     "label-error": cmd_label_error,
     "ceiling": cmd_ceiling, "sim": cmd_sim, "base": cmd_base, "post": cmd_post, "eval": cmd_eval, "trace": cmd_trace,
     "reach": cmd_reach, "servo": cmd_servo, "grasp-height": cmd_grasp_height, "labels": cmd_labels,
     "spread": cmd_spread,
     "byparam": cmd_byparam,
     "fit": cmd_fit, "anchors": cmd_anchors, "corrections": cmd_corrections, "grasps": cmd_grasps}[a.cmd](a)


if __name__ == "__main__":
    main()

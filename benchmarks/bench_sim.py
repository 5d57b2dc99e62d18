"""Simulator generation speed: frames per second on this machine, physics alone, rendering, and
``tacodata.sim.generate`` end to end (simulate + render + encode + write) on 1 and 2 workers, and
``tacodata.sim.deploy.evaluate`` (a policy deployed in-process: physics, rendering, observations).

    uv run python benchmarks/bench_sim.py [--episodes 8] [--size 96] [--tasks wipe_whiteboard insert ...]
    uv run python benchmarks/bench_sim.py --bc --tasks wipe_whiteboard_touch [--bc-demos 20] [--bc-steps 600]

``--bc`` instead measures a behaviour-cloning baseline per task: ``--bc-demos`` expert demos at
64 px, the ``taco`` policy trained on them with ``use_advantage=False`` (plain BC on y = 1), and
``tacodata.sim.deploy.evaluate`` on 30 held-out seeds, with the failures split into "no grasp"
(the onset is the grasp frame: imitation or perception) and "after the grasp" (pressure or jam:
contact).

Prints a markdown table (paste it into benchmarks/RESULTS-sim.md). Each number is the best of
``--repeat`` runs, after a warm-up that pays the one-off imports (pyarrow's pandas shim, lerobot
metadata helpers); the numbers are wall-clock, so run it on an idle machine.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def physics_fps(task: str, episodes: int) -> float:
    from tacodata.sim.episodes import simulate

    frames, t0 = 0, time.perf_counter()
    for i in range(episodes):
        cols, _, _ = simulate(task, i, source="rollout", render=False, policy_seed=i)
        frames += len(cols["action"])
    return frames / (time.perf_counter() - t0)


def best(fn, repeat: int):
    """The run with the highest first value."""
    return max((fn() for _ in range(repeat)), key=lambda r: r[0] if isinstance(r, tuple) else r)


def render_ms(task: str, size: int, n: int = 60) -> float:
    from tacodata.sim.env import SimEnv

    env = SimEnv(task, size=size)
    env.reset(0)
    env.render()
    t0 = time.perf_counter()
    for _ in range(n):
        env.render()
    return 1000 * (time.perf_counter() - t0) / n


def generate_fps(task: str, episodes: int, size: int, workers: int) -> tuple[float, float]:
    from tacodata.sim import generate

    tmp = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        ds = generate(task, tmp / "ds", demos=episodes // 4, rollouts=episodes - episodes // 4, seed=0, size=size,
                      workers=workers, progress=False)
        dt = time.perf_counter() - t0
        return ds.num_frames / dt, dt
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class _Hold:
    """A SimPolicy that costs nothing: what evaluate spends besides the policy."""

    def reset(self) -> None:
        pass

    def act(self, obs):
        import numpy as np

        return np.zeros(7, np.float32)


def evaluate_fps(task: str, episodes: int, size: int) -> float:
    from tacodata.sim.deploy import evaluate

    t0 = time.perf_counter()
    res = evaluate(task, _Hold(), episodes=episodes, seed=0, size=size)
    return sum(r["length"] for r in res["per_episode"]) / (time.perf_counter() - t0)


def bc_baseline(task: str, demos: int, steps: int, episodes: int = 30) -> dict:
    from collections import Counter

    from tacodata.policy import load_sim_policy, train_policy
    from tacodata.sim import generate
    from tacodata.sim.deploy import evaluate
    from tacodata.stages.label import label

    tmp = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        ds = generate(task, tmp / "demos", demos=demos, rollouts=0, seed=0, size=64, workers=1, progress=False)
        pi = train_policy(label(ds, out=tmp / "train", onsets="annotated"), tmp / "pi", steps=steps, batch_size=32,
                          use_advantage=False, threads=1, seed=0)
        t1 = time.perf_counter()
        res = evaluate(task, load_sim_policy(pi), episodes=episodes, seed=0, size=64)
        from tacodata.sim.env import phase_frames

        g = phase_frames(task, res["per_episode"][0]["length"])["grasp_closed"]
        kinds = Counter("success" if r["outcome"] == "success" else "no grasp" if r["failure_onset"] == g
                        else "after the grasp" for r in res["per_episode"])
        return {**{k: res[k] for k in ("success_rate", "wilson95", "task_score")}, "failures": dict(kinds),
                "train_s": t1 - t0}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main_bc(args) -> None:
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    print("| task | demos | steps | success (30 held-out seeds) | Wilson 95 % | task score | outcomes | "
          "generate + train (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for task in args.tasks:
        r = bc_baseline(task, args.bc_demos, args.bc_steps)
        lo, hi = r["wilson95"]
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(r["failures"].items()))
        print(f"| {task} | {args.bc_demos} | {args.bc_steps} | {r['success_rate']:.2f} | {lo:.2f}–{hi:.2f} | "
              f"{r['task_score']:.2f} | {kinds} | {r['train_s']:.0f} |", flush=True)
    print(f"\nload average after: {os.getloadavg()[0]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--tasks", nargs="+", default=["wipe_whiteboard", "insert"])
    ap.add_argument("--bc", action="store_true", help="measure the behaviour-cloning baseline instead")
    ap.add_argument("--bc-demos", type=int, default=20)
    ap.add_argument("--bc-steps", type=int, default=600)
    args = ap.parse_args()
    if args.bc:
        main_bc(args)
        return
    generate_fps("insert", 2, 32, 2)            # warm-up: one-off imports in this process and the workers
    r = args.repeat
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    print("| task | physics only, 1 core (frames/s) | render 64 / 96 / 128 px (ms/frame) "
          f"| generate {args.episodes} episodes at {args.size} px, 1 worker (frames/s, s) | same, 2 workers "
          f"| deploy.evaluate at {args.size} px, idle policy (frames/s) |")
    print("|---|---|---|---|---|---|")
    for task in args.tasks:
        phys = best(partial(physics_fps, task, 4), r)
        rend = " / ".join(f"{min(render_ms(task, s) for _ in range(r)):.1f}" for s in (64, 96, 128))
        g1, t1 = best(partial(generate_fps, task, args.episodes, args.size, 1), r)
        g2, t2 = best(partial(generate_fps, task, args.episodes, args.size, 2), r)
        ev = best(partial(evaluate_fps, task, max(2, args.episodes // 2), args.size), r)
        print(f"| {task} | {phys:.0f} | {rend} | {g1:.0f} ({t1:.1f} s) | {g2:.0f} ({t2:.1f} s) | {ev:.0f} |",
              flush=True)
    quick = min(_quick() for _ in range(r))
    print(f"\n`tacodata demo --quick` setting (2 demos + 4 rollouts, 30 frames, 64 px, 2 workers): {quick:.1f} s")
    print(f"\nload average after: {os.getloadavg()[0]:.1f}")


def _quick() -> float:
    from tacodata.sim import generate

    tmp = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        generate("wipe_whiteboard", tmp / "ds", demos=2, rollouts=4, seed=0, size=64, length=30, progress=False)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

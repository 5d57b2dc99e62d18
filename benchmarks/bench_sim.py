"""Simulator generation speed: frames per second on this machine, physics alone, rendering, and
``tacodata.sim.generate`` end to end (simulate + render + encode + write) on 1 and 2 workers, and
``tacodata.sim.deploy.evaluate`` (a policy deployed in-process: physics, rendering, observations).

    uv run python benchmarks/bench_sim.py [--episodes 8] [--size 96] [--tasks wipe_whiteboard insert ...]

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--tasks", nargs="+", default=["wipe_whiteboard", "insert"])
    args = ap.parse_args()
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

"""Kinematic filtering throughput: FR3 IK and limit checks of T = 49 candidates, one core.

Target (issue 7): at least 500 candidates per second. Candidates are gentle random delta-EE
trajectories from the FR3 home pose (all feasible, so every frame is solved). Time is measured
as process CPU time (one core; the machine's other load does not count) and as wall time.

    uv run python benchmarks/bench_filter.py [--candidates 1024 --horizon 48] [--with-state]

``--with-state`` gives every candidate an ``observation.state`` (its own joint trajectory, as the
sim generator's candidates have), so the workspace check also runs FK on every frame.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--horizon", type=int, default=48)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--with-state", action="store_true", help="Candidates carry observation.state (FK per frame).")
    args = ap.parse_args()
    from tacodata.robot import FR3_HOME
    from tacodata.stages.filter import KinematicCheck

    rng = np.random.default_rng(0)
    n, t = args.candidates, args.horizon + 1
    actions = np.zeros((n, t, 7))
    actions[:, :, :3] = rng.normal(0, 0.003, (n, t, 3))
    actions[:, :, 3:6] = rng.normal(0, 0.006, (n, t, 3))
    q0 = np.tile(FR3_HOME, (n, 1)) + rng.normal(0, 0.05, (n, 7))
    chk = KinematicCheck(fps=10)
    states = np.repeat(q0[:, None], t, axis=1) if args.with_state else None
    chk.check_batch(q0[:2], actions[:2])  # warm-up (imports)
    wall, cpu = time.perf_counter(), time.process_time()
    reasons = []
    for i in range(0, n, args.batch):
        r, _ = chk.check_batch(q0[i:i + args.batch], actions[i:i + args.batch],
                               states=None if states is None else states[i:i + args.batch])
        reasons += r
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    print(json.dumps({"candidates": n, "frames_each": t, "with_state": bool(args.with_state),
                      "valid": sum(r is None for r in reasons),
                      "cpu_s": cpu, "wall_s": wall, "candidates_per_s_cpu": n / cpu,
                      "candidates_per_s_wall": n / wall}, indent=2))


if __name__ == "__main__":
    main()

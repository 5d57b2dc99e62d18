"""IDVM on simulated wipes, full size on the CPU: with and without tactile (Table 2 in miniature).

    uv run python benchmarks/bench_idvm.py [--out benchmarks/out/idvm] [--demos 8] [--rollouts 40]
        [--size 64] [--steps 600] [--threads 1]

Simulates wipe_whiteboard (or reuses OUT/sim), annotates it from the simulator's keyframes, trains
the IDVM twice on the same episode split and step budget (tactile on / off), evaluates both and the
oracle on the held-out episodes, and prints a markdown table plus the JSON it came from.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path


def detection_latency(ds, model, episodes) -> float | None:
    """Mean frames from the annotated onset to the first p̂ < 0, over failed episodes (not a paper
    metric: how soon the sign of p̂ reports the failure; an episode that never turns negative
    counts its remaining length)."""
    import numpy as np

    from tacodata.backends import EpisodeInput

    side = ds.episodes_sidecar.to_pylist()
    lat = []
    for e in episodes:
        onset = side[e]["failure_onset"]
        if side[e]["outcome"] != "failure" or onset < 0:
            continue
        _, p = model.predict(EpisodeInput(ds, e))
        neg = np.flatnonzero(p[onset:] < 0)
        lat.append(int(neg[0]) if len(neg) else len(p) - onset)
    return float(np.mean(lat)) if lat else None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/idvm"))
    ap.add_argument("--task", default="wipe_whiteboard")
    ap.add_argument("--demos", type=int, default=8)
    ap.add_argument("--rollouts", type=int, default=40)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--val-fraction", type=float, default=0.25)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sim", type=Path, default=None, help="an existing raw sim dataset to use")
    args = ap.parse_args()

    import tacodata.dataset as td
    from tacodata.backends import resolve
    from tacodata.models.train import TrainOptions, train
    from tacodata.sim import generate
    from tacodata.stages.annotate import annotate
    from tacodata.stages.evaluate import evaluate

    args.out.mkdir(parents=True, exist_ok=True)
    sim_path = args.sim or args.out / "sim"
    t0 = time.perf_counter()
    raw = td.open(sim_path) if sim_path.exists() else generate(args.task, sim_path, demos=args.demos,
                                                               rollouts=args.rollouts, seed=args.seed,
                                                               size=args.size, workers=2)
    t_sim = time.perf_counter() - t0
    ann_path = args.out / "annotated"
    ds = td.open(ann_path) if ann_path.exists() else annotate(raw, out=ann_path)
    results = {"dataset": str(ds.root), "episodes": ds.num_episodes, "frames": ds.num_frames, "size": args.size,
               "sim_seconds": round(t_sim, 1), "machine": f"{platform.processor() or platform.machine()}, "
                                                           f"threads {args.threads}", "runs": {}}
    for name, tactile in (("tactile", True), ("no-tactile", False)):
        ck = args.out / f"ckpt-{name}-{args.steps}"
        if ck.exists():
            import shutil

            shutil.rmtree(ck)
        opts = TrainOptions(steps=args.steps, batch_size=args.batch_size, image_size=args.size, seed=0,
                            use_tactile=tactile, val_fraction=args.val_fraction, threads=args.threads)
        t0 = time.perf_counter()
        _, rec = train(ds, ck, opts)
        wall = time.perf_counter() - t0
        backend = resolve(f"idvm:{ck}")
        res = evaluate(ds, backend, rec["val_episodes"])
        res.pop("per_episode")
        res["latency"] = detection_latency(ds, backend, rec["val_episodes"])
        results["runs"][name] = {**res, "train_seconds": round(rec["seconds"], 1), "wall_seconds": round(wall, 1),
                                 "steps": rec["steps"], "epochs": rec["epochs"], "val_episodes": rec["val_episodes"]}
        print(name, json.dumps(results["runs"][name]), flush=True)
    val = results["runs"]["tactile"]["val_episodes"]
    o = evaluate(ds, resolve("oracle"), val)
    o.pop("per_episode")
    o["latency"] = detection_latency(ds, resolve("oracle"), val)
    results["runs"]["oracle"] = o
    (args.out / f"results-{args.steps}.json").write_text(json.dumps(results, indent=2))

    def f(x):
        return "–" if x is None else f"{x:.3f}"

    print(f"\n{ds.num_episodes} episodes ({ds.num_frames} frames, {args.size} px); held-out: {len(val)} episodes "
          f"({o['successes']} success, {o['failures']} failure)\n")
    print("| model | train time | Action Loss | progress MSE | SA | VOC | FPL | mean abs(t* − onset) | latency |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in results["runs"].items():
        t = f"{r['train_seconds']:.0f} s, {r['steps']} steps" if "train_seconds" in r else "–"
        print(f"| {name} | {t} | {f(r['action_loss'])} | {f(r['progress_mse'])} | {f(r['sa'])} | {f(r['voc'])} "
              f"| {f(r['fpl'])} | {f(r.get('onset_error_mean'))} | {f(r['latency'])} |")


if __name__ == "__main__":
    main()

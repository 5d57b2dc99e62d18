"""The demo job (CONTRACT §6): one full iteration of the TACO loop on the embedded default.

It is ``tacodata run`` with a built-in recipe: the simulated FR3 wiping a whiteboard, the IDVM
trained from scratch as the value model, the ``sim`` generator for the corrections, then filter
and label; it ends with a Rerun recording of the kept corrections and a summary table.
"""

from __future__ import annotations

import time
from pathlib import Path

import tacodata.dataset as td
from tacodata.dataset import check_target


def demo_recipe(quick: bool, seed: int, policy: bool = False) -> dict:
    from tacodata.loop import DEFAULTS, merge_recipe

    if quick:
        over = {"data": {"sim": {"task": "wipe_whiteboard", "demos": 2, "annotated": 4, "rollouts": 4, "size": 64,
                                 "length": 30, "seed": seed}},
                "anchor": {"window": 3, "eps": 0.01, "max_anchors": 2},
                "imagine": {"k1": 4, "horizon": 8, "seed": seed},
                "calibrate": {"sources": ["demo", "rollout"], "quantile": 0.0, "margin": 1.5, "floor": 0.05},
                "filter": {"k2": 2, "tau_p": 0.0},
                "backends": {"value": {"type": "idvm", "train": {"steps": 120, "batch_size": 32, "image_size": 64,
                                                                 "val_fraction": 0.0, "seed": seed}},
                             "generator": {"type": "sim"}}}
    else:
        over = {"data": {"sim": {"task": "wipe_whiteboard", "demos": 8, "annotated": 16, "rollouts": 16, "size": 96,
                                 "seed": seed}},
                "anchor": {"window": 3, "eps": 0.01, "max_anchors": 3},
                "imagine": {"k1": 8, "horizon": 16, "seed": seed},
                "calibrate": {"sources": ["demo", "rollout"], "quantile": 0.001, "margin": 1.5, "floor": 0.05},
                "filter": {"k2": 4, "tau_p": 0.0},
                "label": {"ratio": "1:1", "seed": seed},
                "backends": {"value": {"type": "idvm", "train": {"steps": 600, "batch_size": 32, "image_size": 64,
                                                                 "seed": seed}},
                             "generator": {"type": "sim"}}}
    recipe = merge_recipe(DEFAULTS, {"name": "demo", "subtasks": ["grasp the eraser", "wipe off the mark"], **over})
    recipe["iterations"] = 1
    if policy:  # the policy steps of Algorithm 1: π₀ on the demos, π₁ by CFG-RL on D_train(1)
        recipe["policy"] = {"train": {"steps": 300 if quick else 1500, "seed": seed, "threads": 1},
                            "eval": {"episodes": 10 if quick else 30, "seed": seed}}
    return recipe


def run_demo(out: Path, *, quick: bool = False, seed: int = 0, policy: bool = False, log=None,
             progress=None) -> dict:
    """Run the demo's loop into ``out`` and save the recording; returns what the summary shows.
    The printing is the command's (tacodata/commands/demo.py)."""
    from tacodata.loop import Loop

    out = Path(out)
    check_target(out)
    t0 = time.perf_counter()
    loop = Loop(demo_recipe(quick, seed, policy), out, log=log, progress=progress)
    summary = loop.run()[0]
    d = out / "iter-1"
    base = td.open(out / "base" / "source")
    demos = sum(1 for r in base.episodes_sidecar.to_pylist() if r["source"] == "demo")
    rollouts = td.open(d / "source").episodes_sidecar.to_pylist()
    success = sum(1 for r in rollouts if r["outcome"] == "success") / max(1, len(rollouts))
    kept = d / "kept"
    rrd = out / "tacodata-demo.rrd"
    if log:
        log("view: saving a Rerun recording")
    from viewer import write_recording

    write_recording(kept if kept.exists() else d / "labelled", rrd)
    return {**summary, "out": str(out), "annotated_episodes": base.num_episodes, "annotated_frames": base.num_frames,
            "demos": demos, "rollout_success_rate": success, "base_policy": loop.base_policy,
            "kept_path": str(kept) if kept.exists() else None, "recording": str(rrd),
            "seconds": round(time.perf_counter() - t0, 1)}

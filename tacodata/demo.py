"""The demo job (CONTRACT §6): one full iteration of the TACO loop on the embedded default.

It is ``tacodata run`` with a built-in recipe: the simulated FR3 wiping a whiteboard, the IDVM
trained from scratch as the value model, the ``sim`` generator for the corrections, then filter
and label; it ends with a Rerun recording of the kept corrections and a summary table.
"""

from __future__ import annotations

import time
from pathlib import Path

from tacodata.dataset.write import check_target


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


def _policy_rows(base: dict | None, summary: dict) -> list[tuple[str, str]]:
    """π₀ and π₁ on held-out scenes (with --policy)."""
    if not base:
        return []

    def fmt(d: dict) -> str:
        lo, hi = d["policy_wilson95"]
        return f"{d['policy_success']:.0%} [{lo:.0%}, {hi:.0%}], TS {d['policy_task_score']:.2f}"

    n = base["policy_eval_episodes"]
    return [("policy π₀", f"{fmt(base)} on {n} held-out scenes (warm start on the demos)"),
            ("policy π₁", f"{fmt(summary)} (CFG-RL on the training set)")]


def _shares(summary: dict) -> str:
    """The filter's rejections per reason, as shares of the candidates."""
    rej = summary.get("rejections") or {}
    n = max(1, summary.get("candidates") or 0)
    return ", ".join(f"{k} {v / n:.0%}" for k, v in sorted(rej.items(), key=lambda kv: -kv[1])) or "none"


def run_demo(out: Path, *, quick: bool = False, seed: int = 0, policy: bool = False) -> dict:
    from rich.console import Console
    from rich.table import Table

    import tacodata.dataset as td
    from tacodata.commands._ui import bar
    from tacodata.loop import Loop

    con = Console(stderr=True)
    out = Path(out)
    check_target(out)
    t0 = time.perf_counter()
    loop = Loop(demo_recipe(quick, seed, policy), out, log=lambda m: con.print(f"  {m}", highlight=False),
                progress=bar("imagine"))
    summary = loop.run()[0]
    d = out / "iter-1"
    base = td.open(out / "base" / "source")
    side = base.episodes_sidecar.to_pylist()
    demos = sum(1 for r in side if r["source"] == "demo")
    src = td.open(d / "source")
    rollouts = src.episodes_sidecar.to_pylist()
    success = sum(1 for r in rollouts if r["outcome"] == "success") / max(1, len(rollouts))
    kept_path = d / "kept"
    rrd = out / "tacodata-demo.rrd"
    with con.status("view: saving a Rerun recording"):
        from viewer import write_recording

        target = kept_path if kept_path.exists() else d / "labelled"
        write_recording(target, rrd)

    table = Table(title=f"tacodata demo → {out}", title_justify="left", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    rows = [
        ("annotated set", f"{base.num_episodes} simulated episodes ({demos} demos, {base.num_episodes - demos} "
                          f"annotated scripted), {base.num_frames} frames: trains the IDVM"),
        ("rollouts", f"{src.num_episodes} outcome-only, {success:.0%} success ({summary['failed_rollouts']} failed)"),
        ("anchors", f"{summary['anchors']} failure-adjacent states (value model: IDVM)"),
        ("candidates", f"{summary['candidates']} imagined by the sim generator"),
        ("kept", f"{summary['kept']} after FR3 kinematic + tactile filtering and gain ranking"),
        ("filter drops", _shares(summary)),
        ("replay pass", f"{summary['replay_pass']:.0%} of {summary['replayed']} kept corrections replayed in MuJoCo"
                        if summary.get("replay_pass") is not None else "nothing kept to replay"),
        ("training set", f"{summary['train_episodes']} episodes, {summary['train_frames']} frames, "
                         f"y=1 on {summary['label_positive_share']:.0%}"),
        ("recording", f"{rrd}  (rerun {rrd})"),
        *_policy_rows(loop.base_policy, summary),
        ("versions", f"{out / 'base'}/{{source,annotated,labelled}}, {d}/{{source,progress,anchored,candidates,"
                     f"kept,labelled,train}}"),
    ]
    for k, v in rows:
        table.add_row(k, v)
    Console().print(table)
    seconds = round(time.perf_counter() - t0, 1)
    con.print(f"done in {seconds} s. Next: tacodata info {d / 'train'}  ·  tacodata log {d / 'train'}  ·  "
              f"tacodata view {kept_path if kept_path.exists() else d / 'labelled'}")
    return {**summary, "rollout_success_rate": success, "seconds": seconds, "recording": str(rrd)}

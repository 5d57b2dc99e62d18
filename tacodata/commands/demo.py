"""``tacodata demo``: the main job on the embedded default (CONTRACT §6)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def demo(
    out: Annotated[Path, typer.Option("-o", "--out", help="Directory for everything the demo writes.")] = Path(
        "tacodata-demo"
    ),
    quick: Annotated[bool, typer.Option("--quick", help="Few, short episodes.")] = False,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    policy: Annotated[bool, typer.Option("--policy", help="Also warm-start π₀ on the demos, train π₁ by CFG-RL on "
                                                          "the training set and evaluate both on held-out scenes "
                                                          "(several minutes more).")] = False,
) -> None:
    """One full iteration of the TACO loop on the simulated FR3, ending with a Rerun recording.

    Example: [bold]tacodata demo --quick[/bold]
    """
    from rich.console import Console

    from tacodata.commands._ui import bar, print_table
    from tacodata.demo import run_demo

    con = Console(stderr=True)
    res = run_demo(out, quick=quick, seed=seed, policy=policy, log=lambda m: con.print(f"  {m}", highlight=False),
                   progress=bar("imagine"))
    print_table(f"tacodata demo → {out}", summary_rows(res))
    d = Path(res["out"]) / "iter-1"
    con.print(f"done in {res['seconds']} s. Next: tacodata info {d / 'train'}  ·  tacodata log {d / 'train'}  ·  "
              f"tacodata view {res['kept_path'] or d / 'labelled'}")


def summary_rows(res: dict) -> list[tuple[str, str]]:
    """The demo's summary table."""
    d = Path(res["out"]) / "iter-1"
    n = res["annotated_episodes"]
    return [
        ("annotated set", f"{n} simulated episodes ({res['demos']} demos, {n - res['demos']} annotated scripted), "
                          f"{res['annotated_frames']} frames: trains the IDVM"),
        ("rollouts", f"{res['rollouts']} outcome-only, {res['rollout_success_rate']:.0%} success "
                     f"({res['failed_rollouts']} failed)"),
        ("anchors", f"{res['anchors']} failure-adjacent states (value model: IDVM)"),
        ("candidates", f"{res['candidates']} imagined by the sim generator"),
        ("kept", f"{res['kept']} after FR3 kinematic + tactile filtering and gain ranking"),
        ("filter drops", _shares(res)),
        ("replay pass", f"{res['replay_pass']:.0%} of {res['replayed']} kept corrections replayed in MuJoCo"
                        if res.get("replay_pass") is not None else "nothing kept to replay"),
        ("training set", f"{res['train_episodes']} episodes, {res['train_frames']} frames, "
                         f"y=1 on {res['label_positive_share']:.0%}"),
        ("recording", f"{res['recording']}  (rerun {res['recording']})"),
        *_policy_rows(res["base_policy"], res),
        ("versions", f"{Path(res['out']) / 'base'}/{{source,annotated,labelled}}, {d}/{{source,progress,anchored,"
                     f"candidates,kept,labelled,train}}"),
    ]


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
    """The filter's drops per reason, as shares of the candidates."""
    rej = summary.get("rejections") or {}
    n = max(1, summary.get("candidates") or 0)
    return ", ".join(f"{k} {v / n:.0%}" for k, v in sorted(rej.items(), key=lambda kv: -kv[1])) or "none"


def register(app: typer.Typer) -> None:
    app.command()(demo)

"""``tacodata run``: the whole loop (Algorithm 1) from a recipe."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import bar, stdout_console


def run(
    recipe: Annotated[Path, typer.Argument(help="Recipe YAML (schemas/recipe.schema.json).", show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Directory for every version of every iteration.",
                                      show_default=False)],
    iterations: Annotated[int | None, typer.Option(help="Iterations (default: the recipe's).")] = None,
    runner: Annotated[str | None, typer.Option(help="local, ray (a local Ray instance) or ray:ADDRESS "
                                                    "(default: the recipe's).")] = None,
    check: Annotated[bool, typer.Option("--check", help="Validate every path, the columns each stage needs, the "
                                                        "backends and checkpoints; print the plan; write nothing.")
                     ] = False,
) -> None:
    """Run the recipe's loop (Algorithm 1): the annotated set once, then each iteration's rollouts.

    Per iteration, its outcome-only rollouts go through progress → anchor → imagine → filter →
    label → D_train (and, with a policy section, the CFG-RL policy).

    Rerunning the same command resumes where it stopped; with more data.rollouts listed, it
    runs the iterations that now have data.

    Example: [bold]tacodata run recipes/wipe_whiteboard_sim.yaml -o runs/wipe --check[/bold]
    """
    from rich.console import Console
    from rich.table import Table

    from tacodata.errors import TacoError
    from tacodata.loop import Loop, load_recipe, plan

    con = Console(stderr=True)
    r = load_recipe(recipe)
    if iterations is not None and iterations < 1:
        raise TacoError(f"--iterations must be at least 1, got {iterations}")
    if check:
        for line in plan(r, out, iterations):
            print(line)
        print("check: ok (nothing written)")
        return
    loop = Loop(r, out, runner=runner, log=lambda m: con.print(f"  {m}", highlight=False), progress=bar("anchors"))
    summaries = loop.run(iterations)
    table = Table(title=f"tacodata run {r['name']} → {out}", title_justify="left")
    cols = {"iteration": "k", "rollouts": "rollouts", "rollout_success": "success", "anchors": "anchors",
            "candidates": "cands", "kept": "kept", "replay_pass": "replay", "train_episodes": "D_train",
            "label_positive_share": "y=1"}
    if any("policy_success" in s for s in summaries):
        cols.update(policy_success="π_k success", policy_task_score="π_k TS")
    shares = ("label_positive_share", "rollout_success", "replay_pass", "policy_success")
    for head in cols.values():
        table.add_column(head, justify="right")
    for s in summaries:
        table.add_row(*(f"{s[c]:.0%}" if c in shares and s.get(c) is not None else
                        f"{s[c]:.3f}" if c == "policy_task_score" and s.get(c) is not None else
                        str(s.get(c, "")) for c in cols))
    wide = stdout_console()
    wide.print(table)
    if loop.base_policy:
        b = loop.base_policy
        lo, hi = b["policy_wilson95"]
        wide.print(f"π₀ (warm start on the demos): success {b['policy_success']:.0%} [{lo:.0%}, {hi:.0%}], "
                        f"TS {b['policy_task_score']:.3f} on {b['policy_eval_episodes']} held-out scenes",
                        highlight=False)
    for s in summaries:
        if s.get("rejections"):
            shares = ", ".join(f"{k} {v}" for k, v in sorted(s["rejections"].items(), key=lambda kv: -kv[1]))
            con.print(f"  iteration {s['iteration']} filter rejections: {shares}", highlight=False)
    if loop.pending:
        con.print(f"[bold]next:[/bold] {loop.pending['message']}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command()(run)

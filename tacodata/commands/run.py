"""``tacodata run``: the whole loop (Algorithm 1) from a recipe."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import bar


def run(
    recipe: Annotated[Path, typer.Argument(help="Recipe YAML (schemas/recipe.schema.json).", show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Directory for every version of every iteration.",
                                      show_default=False)],
    iterations: Annotated[int | None, typer.Option(help="Iterations (default: the recipe's).")] = None,
    runner: Annotated[str | None, typer.Option(help="local, ray (a local Ray instance) or ray:ADDRESS "
                                                    "(default: the recipe's).")] = None,
) -> None:
    """Run the recipe's loop: annotate → progress → anchor → imagine → filter → label, per iteration.

    Rerunning the same command resumes where it stopped.

    Example: [bold]tacodata run recipes/wipe_whiteboard_sim.yaml -o runs/wipe --iterations 2[/bold]
    """
    from rich.console import Console
    from rich.table import Table

    from tacodata.loop import Loop, load_recipe

    con = Console(stderr=True)
    r = load_recipe(recipe)
    if iterations is not None and iterations < 1:
        from tacodata.errors import TacoError

        raise TacoError(f"--iterations must be at least 1, got {iterations}")
    loop = Loop(r, out, runner=runner, log=lambda m: con.print(f"  {m}", highlight=False), progress=bar("anchors"))
    summaries = loop.run(iterations)
    table = Table(title=f"tacodata run {r['name']} → {out}", title_justify="left")
    cols = {"iteration": "iter", "episodes": "episodes", "failed_rollouts": "failed", "anchors": "anchors",
            "candidates": "candidates", "kept": "kept", "train_episodes": "train eps", "label_positive_share": "y=1"}
    for head in cols.values():
        table.add_column(head, justify="right")
    for s in summaries:
        table.add_row(*(f"{s[c]:.0%}" if c == "label_positive_share" else str(s.get(c, "")) for c in cols))
    Console().print(table)


def register(app: typer.Typer) -> None:
    app.command()(run)

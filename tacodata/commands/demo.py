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
    from tacodata.demo import run_demo

    run_demo(out, quick=quick, seed=seed, policy=policy)


def register(app: typer.Typer) -> None:
    app.command()(demo)

"""``tacodata imagine``: candidate corrections from anchors."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import bar, print_stats, print_table


def imagine(
    src: Annotated[Path, typer.Argument(help="Dataset written by anchor (anchors + progress_pred).",
                                        show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Candidates dataset to write (must not exist).",
                                      show_default=False)],
    generator: Annotated[str, typer.Option(help="Generator backend: 'sim' (simulated datasets) or 'vtdit:CKPT'.")],
    model: Annotated[str, typer.Option(help="Labelling model for action and progress_pred, e.g. 'idvm:CKPT'.")],
    k1: Annotated[int, typer.Option("--k1", help="Candidates per anchor.")] = 32,
    horizon: Annotated[int, typer.Option(help="Future horizon H; a candidate has H + 1 frames.")] = 48,
    seed: Annotated[int, typer.Option(help="Base seed; candidate seeds derive from it and the anchor.")] = 0,
) -> None:
    """Sample K1 visuo-tactile candidates per anchor and label them frame by frame.

    An interrupted run resumes: rerun the same command.

    Example: [bold]tacodata imagine demo/anchored --generator sim --model idvm:ckpt --k1 8 -o demo/cands[/bold]
    """
    import numpy as np

    import tacodata.dataset as td
    from tacodata.backends import Generator, ProgressModel, resolve
    from tacodata.stages.imagine import imagine as run

    ds = td.open(src)
    gen = resolve(generator, Generator)
    lab = resolve(model, ProgressModel)
    per_anchor: list[tuple[str, str]] = []
    reused = []

    def note(row, path):
        reused.append(bool(row.get("reused")))
        with np.load(path) as z:
            gains = z["progress_pred"][:, -1] - z["anchor_progress"][0]
        per_anchor.append((f"  episode {row['episode_index']} frame {row['frame_index']}",
                           f"gain {gains.min():+.3f} … {gains.max():+.3f} (mean {gains.mean():+.3f})"))

    try:
        res = run(ds, gen, lab, out=out, k1=k1, horizon=horizon, seed=seed, generator_spec=generator,
                  model_spec=model, progress=bar(f"imagine ({generator})"), on_unit=note)
    finally:
        if hasattr(gen, "close"):
            gen.close()
    if any(reused):
        from rich.console import Console

        Console(stderr=True, soft_wrap=True).print(f"imagine: reused {sum(reused)} finished anchors of an "
                                                   f"interrupted run", highlight=False)
    print_table("imagine", [("output", str(res.root)), ("anchors", str(len(per_anchor))),
                            ("candidates", f"{res.num_episodes} × {horizon + 1} frames")] + per_anchor[:20]
                + ([("  …", f"{len(per_anchor) - 20} more anchors")] if len(per_anchor) > 20 else []))
    print_stats("imagine", res.stats)


def register(app: typer.Typer) -> None:
    app.command()(imagine)

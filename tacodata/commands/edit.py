"""``tacodata select``, ``split`` and ``merge``: episode edits that keep sidecars and lineage."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

Out = Annotated[Path, typer.Option("-o", "--out", help="The new version (must not exist).", show_default=False)]
In = Annotated[Path, typer.Argument(help="A dataset version.", show_default=False)]


def _done(ds, stage: str) -> None:
    from rich.console import Console

    from tacodata.commands._ui import print_stats, print_table

    side = ds.episodes_sidecar.to_pylist()
    counts: dict[str, int] = {}
    for r in side:
        counts[f"{r['source']}/{r['outcome']}"] = counts.get(f"{r['source']}/{r['outcome']}", 0) + 1
    groups = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    print_table(str(ds.root), [("episodes", f"{ds.num_episodes} ({groups})"), ("frames", str(ds.num_frames)),
                               ("lineage", ds.lineage["id"])])
    print_stats(stage, ds.stats)
    Console(stderr=True).print(f"next: tacodata info {ds.root}", highlight=False)


def select(
    path: In,
    out: Out,
    episodes: Annotated[str | None, typer.Option(help="Episode indices and ranges, e.g. 0,2,5-9.")] = None,
    source: Annotated[str | None, typer.Option(help="Only episodes of this source (demo, rollout, imagined).")] = None,
    outcome: Annotated[str | None, typer.Option(help="Only episodes with this outcome (success, failure).")] = None,
) -> None:
    """A new version with some of the episodes (renumbered), sidecars and lineage kept.

    Example: [bold]tacodata select train -o failures --source rollout --outcome failure[/bold]
    """
    import tacodata.dataset as td
    from tacodata.errors import BadInput
    from tacodata.stages.edit import matching, parse_episodes
    from tacodata.stages.edit import select as run

    ds = td.open(path)
    side = ds.require_sidecar("select").to_pylist()
    chosen = set(parse_episodes(episodes, ds.num_episodes)) if episodes else set(range(ds.num_episodes))
    chosen &= set(matching(side, source, outcome))
    if not chosen:
        raise BadInput(f"{path}: no episode matches the selection")
    _done(run(ds, sorted(chosen), out=out), "select")


def split(
    path: In,
    out: Out,
    val: Annotated[float, typer.Option(help="Share of each (source, outcome) group that goes to OUT/val.")] = 0.2,
    seed: Annotated[int, typer.Option(help="Seed of the split.")] = 0,
) -> None:
    """Split into OUT/train and OUT/val, stratified by source and outcome.

    Example: [bold]tacodata split train -o parts --val 0.2[/bold]
    """
    import tacodata.dataset as td
    from tacodata.stages.edit import split as run

    for part in run(td.open(path), out=out, val=val, seed=seed):
        _done(part, f"split ({part.root.name})")


def merge(
    paths: Annotated[list[Path], typer.Argument(help="Two or more dataset versions, in order.", show_default=False)],
    out: Out,
) -> None:
    """One version with every episode of each input, in order (same fps and cameras).

    Example: [bold]tacodata merge wipe-a wipe-b -o wipe[/bold]
    """
    import tacodata.dataset as td
    from tacodata.stages.edit import merge as run

    _done(run([td.open(p) for p in paths], out=out), "merge")


def register(app: typer.Typer) -> None:
    app.command()(select)
    app.command()(split)
    app.command()(merge)

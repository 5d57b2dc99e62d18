"""``tacodata info`` and ``tacodata log``: what a dataset version holds and where it came from."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Annotated

import typer

DirArg = Annotated[Path, typer.Argument(help="A LeRobot v3.0 dataset directory.", show_default=False)]


def info(path: DirArg, as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """Features, episodes, sources, outcomes and the lineage id of a dataset.

    Example: [bold]tacodata info tacodata-demo/base/source[/bold]
    """
    from rich.console import Console
    from rich.table import Table

    import tacodata.dataset as td
    from tacodata.dataset.sidecar import default_episodes

    ds = td.open(path).check()
    problem = ds.sidecar_problem()
    # A broken sidecar is reported, not fatal: info is how one finds out what is wrong.
    side = default_episodes(ds.num_episodes) if problem else ds.episodes_sidecar
    sources = Counter(side["source"].to_pylist())
    outcomes = Counter(side["outcome"].to_pylist())
    lineage = ds.lineage or {}
    summary = {
        "path": str(ds.root), "fps": ds.fps, "episodes": ds.num_episodes, "frames": ds.num_frames,
        "tasks": ds.tasks, "sources": dict(sources), "outcomes": dict(outcomes),
        "robot": ds.robot, "lineage_id": lineage.get("id"), "stage": lineage.get("stage"),
        "stage_stats": lineage.get("stats"),
        "features": {k: {"dtype": f["dtype"], "shape": f["shape"]} for k, f in ds.features.items()},
        "warnings": [problem] if problem else [],
    }
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    con = Console()
    con.print(f"[bold]{ds.root}[/bold]  {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps} fps")
    if problem:
        con.print(f"[bold yellow]warning:[/bold yellow] {problem}", highlight=False, soft_wrap=True)
    con.print(f"lineage id: {lineage.get('id', '(none: not written by tacodata)')}"
              + (f"  stage: {lineage['stage']}" if lineage.get("stage") else ""))
    if ds.stats is not None:
        con.print(f"stage stats: {ds.stats.text()}", highlight=False, soft_wrap=True)
    con.print("sources: " + (", ".join(f"{k} {v}" for k, v in sorted(sources.items())) or "-"))
    con.print("outcomes: " + (", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())) or "-"))
    con.print("tasks: " + "; ".join(ds.tasks))
    table = Table("feature", "dtype", "shape", "names", box=None)
    for name, feat in ds.features.items():
        names = feat.get("names")
        shown = ", ".join(map(str, names))[:60] if isinstance(names, list) else ""
        table.add_row(name, feat["dtype"], str(tuple(feat["shape"])), shown)
    con.print(table)


def log(path: DirArg) -> None:
    """The lineage chain of a version, back to the first one.

    Example: [bold]tacodata log tacodata-demo/iter-1/train[/bold]
    """
    from rich.console import Console

    import tacodata.dataset as td
    from tacodata.dataset.lineage import chain
    from tacodata.stats import Stats

    td.open(path)  # a clear error if this is not a dataset
    con = Console()
    for i, (root, record) in enumerate(chain(path)):
        if record is None:
            note = "(no lineage.json: the first version)" if td.is_dataset(root) else "(missing)"
            con.print(f"{'  ' * i}{root}  {note}")
            continue
        params = ", ".join(f"{k}={v}" for k, v in record.get("params", {}).items())
        con.print(f"{'  ' * i}[bold]{record['id']}[/bold]  {record['stage']}  {record['created']}  {root}")
        if params:
            con.print(f"{'  ' * i}  {params}")
        if record.get("stats"):
            con.print(f"{'  ' * i}  {Stats.from_dict(record['stats']).text()}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command()(info)
    app.command()(log)

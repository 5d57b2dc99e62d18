"""``tacodata ingest``: MCAP robot recordings → a new LeRobot v3.0 dataset."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer


def ingest(
    files: Annotated[list[Path] | None, typer.Argument(help="MCAP files (default: the mapping's 'files').",
                                                      show_default=False)] = None,
    out: Annotated[Path, typer.Option("-o", "--out", help="The new dataset directory (must not exist).")] = ...,
    mapping: Annotated[Path, typer.Option("--mapping", "-m", help="Topic mapping YAML "
                                          "(schemas/mapping.schema.json).")] = ...,
    task: Annotated[str | None, typer.Option(help="Task text for every episode (overrides mapping and markers).")
                    ] = None,
    salvage: Annotated[bool, typer.Option(help="Keep the messages before the damage in a truncated or "
                                          "damaged file instead of refusing it.")] = False,
    report: Annotated[Path | None, typer.Option(help="Also write the ingest report (JSON) here.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Resample MCAP recordings (ROS 2 CDR or JSON) onto the mapping's fps grid and write a dataset.

    One file is one episode unless the mapping names an episode marker topic. The report lists
    per-stream rates, out-of-order timestamps and frames dropped by the max-age rule.

    Example: [bold]tacodata ingest run1.mcap run2.mcap -o datasets/real --mapping recipes/mappings/fr3_ros2.yaml[/bold]
    """
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from tacodata.io.mapping import load_mapping
    from tacodata.io.mcap_ingest import ingest as run

    m = load_mapping(mapping)
    con = Console(stderr=as_json)
    with Progress(console=con, transient=True) as bar:
        n = len(files or m.files)
        job = bar.add_task("reading", total=n + 1)

        def step(what: str) -> None:
            bar.update(job, advance=1, description=what)

        ds, rep = run(list(files or []), m, out, salvage=salvage, task=task, on_progress=step)
    if report:
        report.write_text(json.dumps(rep, indent=2))
    if as_json:
        print(json.dumps(rep, indent=2))
        return
    con.print(f"[bold]{ds.root}[/bold]: {rep['episodes']} episodes, {rep['frames']} frames at {rep['fps']} fps, "
              f"{rep['dropped_frames']} grid frames dropped")
    for f in rep["files"]:
        kept = sum(e["frames"] for e in f["episodes"])
        con.print(f"{f['path']}: {len(f['episodes'])} episode(s), {kept} frames"
                  + (f"; unused topics: {', '.join(f['unused_topics'])}" if f["unused_topics"] else ""))
        if f["damaged"]:
            con.print(f"[yellow]  damaged ({f['damaged']}); kept the messages before it[/yellow]")
        table = Table("stream", "topic", "msgs", "Hz", "method", "unsorted", "stale", box=None, padding=(0, 1))
        for name, st in f["streams"].items():
            stale = sum(e["stale_by_stream"][name] for e in f["episodes"])
            table.add_row(name, st["topic"], str(st["messages"]), f"{st['rate_hz']:.1f}", st["method"],
                          str(st["out_of_order"]), str(stale))
        con.print(table)


def register(app: typer.Typer) -> None:
    app.command()(ingest)

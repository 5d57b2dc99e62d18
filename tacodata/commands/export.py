"""``tacodata export``: a dataset → another format (``mcap`` for Foxglove and Rerun)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def _mcap(path: Path, out: Path, jpeg_quality: int) -> str:
    from rich.progress import Progress

    import tacodata.dataset as td
    from tacodata.io.mcap_export import export_mcap

    ds = td.open(path)
    with Progress(transient=True) as bar:
        job = bar.add_task("exporting", total=ds.num_episodes)
        export_mcap(ds, out, jpeg_quality=jpeg_quality, on_episode=lambda ep: bar.advance(job))
    return f"{out}: {ds.num_episodes} episodes, {ds.num_frames} frames (open it in Foxglove or `rerun {out}`)"


# One function per format; more formats (rlinf, sarm) add an entry here.
FORMATS = {"mcap": _mcap}


def export(
    path: Annotated[Path, typer.Argument(help="A LeRobot v3.0 dataset directory.", show_default=False)],
    fmt: Annotated[str, typer.Option("--format", "-f", help=f"Output format: {', '.join(FORMATS)}.")] = "mcap",
    out: Annotated[Path, typer.Option("-o", "--out", help="The output file (must not exist).")] = ...,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality of camera frames (mcap).")] = 90,
) -> None:
    """Write a dataset to another format; the input is only read.

    mcap: camera frames as foxglove.CompressedImage JPEG, tactile, joint states, actions and
    per-frame columns as JSON channels, episode start/end markers.

    Example: [bold]tacodata export datasets/real --format mcap -o real.mcap[/bold]
    """
    from rich.console import Console

    from tacodata.errors import TacoError

    fn = FORMATS.get(fmt)
    if fn is None:
        raise TacoError(f"--format {fmt!r} is not one of {', '.join(FORMATS)}")
    Console().print(fn(path, out, jpeg_quality))


def register(app: typer.Typer) -> None:
    app.command()(export)

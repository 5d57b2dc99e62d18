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


def _labels(fmt: str):
    def run(path: Path, out: Path, jpeg_quality: int, tag: str = "tacodata") -> str:
        import tacodata.dataset as td
        from tacodata.stages.export_labels import export_labels

        res = export_labels(td.open(path), fmt, out, tag=tag)
        what = td.meta_rel(f"advantages_{tag}.parquet") if fmt == "rlinf" else "sarm_progress.parquet"
        return f"{res.root}: the dataset (hard-linked) with {what}"

    return run


# One function per format.
FORMATS = {"mcap": _mcap, "rlinf": _labels("rlinf"), "sarm": _labels("sarm")}


def export(
    path: Annotated[Path, typer.Argument(help="A LeRobot v3.0 dataset directory.", show_default=False)],
    fmt: Annotated[str, typer.Option("--format", "-f", help=f"Output format: {', '.join(FORMATS)}.")] = "mcap",
    out: Annotated[Path, typer.Option("-o", "--out", help="The output file (must not exist).")] = ...,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality of camera frames (mcap).")] = 90,
    tag: Annotated[str, typer.Option(help="rlinf: the {tag} of RLinf's advantages_{tag}.parquet.")] = "tacodata",
) -> None:
    """Write a dataset to another format; the input is only read.

    mcap: camera frames as foxglove.CompressedImage JPEG, tactile, joint states, actions and
    per-frame columns as JSON channels, episode start/end markers.
    rlinf: a new version with meta/advantages_{tag}.parquet (boolean advantage per frame).
    sarm: a new version with sarm_progress.parquet (unsigned keyframe progress).

    Example: [bold]tacodata export datasets/real --format mcap -o real.mcap[/bold]
    """
    from rich.console import Console

    from tacodata.errors import TacoError

    fn = FORMATS.get(fmt)
    if fn is None:
        raise TacoError(f"--format {fmt!r} is not one of {', '.join(FORMATS)}")
    Console().print(fn(path, out, jpeg_quality) if fmt == "mcap" else fn(path, out, jpeg_quality, tag))


def register(app: typer.Typer) -> None:
    app.command()(export)

"""``tacodata view``: a dataset in Rerun: video, 12-D forces, progress, anchors and candidates."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

DirArg = Annotated[Path, typer.Argument(help="A LeRobot v3.0 dataset directory.", show_default=False)]


def view(
    path: DirArg,
    episode: Annotated[list[int] | None, typer.Option(
        "--episode", "-e", help="Episode to show (repeat for several). Default: all.", show_default=False)] = None,
    save: Annotated[Path | None, typer.Option(
        "--save", help="Write the recording to this .rrd file (refuses to overwrite).", show_default=False)] = None,
    web: Annotated[bool, typer.Option(
        "--web", help="Serve the web viewer on 127.0.0.1 until Ctrl-C.")] = False,
    parent: Annotated[Path | None, typer.Option(
        "--parent", help="For a candidates dataset: the dataset the candidates were imagined from "
                         "(default: lineage.json parents[0].path).", show_default=False)] = None,
    verdicts: Annotated[Path | None, typer.Option(
        "--verdicts", help="For a candidates dataset: the filter output whose verdicts.parquet gives every "
                           "candidate its verdict, reason, gain and kept mark.", show_default=False)] = None,
    web_port: Annotated[int, typer.Option("--web-port", help="HTTP port of the web viewer.")] = 9090,
    grpc_port: Annotated[int, typer.Option("--grpc-port", help="gRPC port the web viewer reads from.")] = 9876,
) -> None:
    """Show a dataset in Rerun: video, the four force–torque plots, progress, anchors, labels.

    Video goes by reference (never re-encoded), with the progress target and prediction, anchors,
    failure onset and advantage; for a candidates dataset, each anchor's real context beside its
    candidates with the filter's verdict, reason and gain.

    Without --save or --web the native viewer opens (it needs a display).

    Example: [bold]tacodata view tacodata-demo/iter-1/train --episode 3 --save ep3.rrd[/bold]
    Example: [bold]tacodata view CANDS --verdicts KEPT --web[/bold]
    """
    import os
    import sys
    import tempfile

    from rich.console import Console

    from tacodata.errors import TacoError
    from viewer import write_recording

    con = Console(stderr=True)
    if not save and not web and sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise TacoError("no display for the native viewer: use --save FILE.rrd or --web")
    tmpdir = None
    out = save
    if out is None:
        tmpdir = tempfile.TemporaryDirectory(prefix="tacodata-view-")
        out = Path(tmpdir.name) / f"{Path(path).name or 'dataset'}.rrd"
    try:
        with con.status("logging to Rerun…"):
            summary = write_recording(path, out, episodes=episode, parent=parent, verdicts=verdicts)
        size = out.stat().st_size
        shown = [f"{len(summary.episodes)} episodes"]
        if summary.candidates:
            shown.append(f"{summary.candidates} candidates of {summary.anchors} anchors")
        con.print(f"{', '.join(shown)}, {summary.frames} frames; {summary.video_files} video asset(s) by reference "
                  f"({summary.video_bytes / 1e6:.2f} MB); recording {size / 1e6:.2f} MB")
        if save:
            con.print(f"saved [bold]{out}[/bold]  (open with: rerun {out})")
        if web:
            from viewer.serve import serve_web

            serve_web(out, web_port=web_port, grpc_port=grpc_port, console=con)
        elif not save:
            from viewer.serve import open_native

            open_native(out)
    finally:
        if tmpdir is not None:
            tmpdir.cleanup()


def register(app: typer.Typer) -> None:
    app.command()(view)

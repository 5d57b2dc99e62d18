"""``tacodata calibrate`` and ``tacodata filter``: tactile bounds, validity and gain ranking."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import bar, print_table


def calibrate(
    src: Annotated[Path, typer.Argument(help="Dataset with valid real trajectories.", show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Bounds JSON to write (must not exist).",
                                      show_default=False)],
    sources: Annotated[str, typer.Option(help="Comma-separated sources whose successful episodes count as "
                                              "valid (demo, rollout).")] = "demo",
    quantile: Annotated[float, typer.Option(help="Robust quantile q: bounds from the q and 1−q quantiles.")] = 0.001,
    margin: Annotated[float, typer.Option(help="Widen each range by this share of its width.")] = 0.25,
    floor: Annotated[float, typer.Option(help="Smallest half-margin and change bound (N or N·m).")] = 0.05,
) -> None:
    """Per-channel tactile bounds (magnitude and frame-to-frame change) from valid trajectories.

    Example: [bold]tacodata calibrate demo/source -o bounds.json[/bold]
    """
    import tacodata.dataset as td
    from tacodata.dataset.write import check_target
    from tacodata.stages.calibrate import calibrate as run

    check_target(out)
    doc = run(td.open(src), sources=tuple(s.strip() for s in sources.split(",") if s.strip()),
              quantile=quantile, margin=margin, floor=floor)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.rename(out)
    rows = [(name, f"[{lo:8.3f}, {hi:8.3f}]  Δ ≤ {d:.3f}") for name, lo, hi, d in
            zip(doc["channels"], doc["min"], doc["max"], doc["max_change"], strict=True)]
    print_table(f"calibrate → {out} ({doc['source']['episodes']} episodes, {doc['source']['frames']} frames)", rows)


def filter(  # noqa: A001 - the command's name
    cands: Annotated[Path, typer.Argument(help="Candidates dataset (the output of imagine).", show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Dataset of retained candidates (must not exist).",
                                      show_default=False)],
    bounds: Annotated[Path, typer.Option(help="Tactile bounds JSON from `tacodata calibrate`.", show_default=False)],
    k2: Annotated[int, typer.Option("--k2", help="Keep at most this many candidates per anchor.")] = 8,
    tau_p: Annotated[float, typer.Option("--tau-p", help="Minimum progress gain g_j to keep a candidate.")] = 0.0,
    workspace: Annotated[str | None, typer.Option(help="TCP box xmin,xmax,ymin,ymax,zmin,zmax in m "
                                                       "(default: robot.json's, else the FR3's reach).")] = None,
    parent: Annotated[Path | None, typer.Option(help="The dataset the anchors came from (default: from lineage), "
                                                     "when the candidates' sidecar lacks anchor states.")] = None,
) -> None:
    """Kinematic and tactile validity, then the top-K2 candidates by progress gain per anchor.

    Example: [bold]tacodata filter demo/candidates --bounds bounds.json --k2 8 --tau-p 0.05 -o demo/kept[/bold]
    """
    import tacodata.dataset as td
    from tacodata.stages.calibrate import load_bounds
    from tacodata.stages.filter import Workspace, filter_candidates

    ds = td.open(cands)
    doc = load_bounds(bounds)
    ws = Workspace.parse(workspace) if workspace else None
    res, summary = filter_candidates(ds, out=out, bounds=doc, k2=k2, tau_p=tau_p, workspace=ws,
                                     parent=td.open(parent) if parent else None, progress=bar("filter"))
    verdicts = res.sidecar("verdicts")
    gains = [g for g, k in zip(verdicts["gain"].to_pylist(), verdicts["kept"].to_pylist(), strict=True) if k]
    rows = [("output", str(res.root)), ("candidates", str(verdicts.num_rows)),
            ("kept", f"{summary['kept']} (gain {min(gains):.3f} … {max(gains):.3f})")]
    rows += [(f"  {k}", str(v)) for k, v in sorted(summary.items(), key=lambda kv: -kv[1]) if k != "kept"]
    print_table("filter: reasons", rows)


def replay(
    cands: Annotated[Path, typer.Argument(help="Candidates dataset (e.g. the output of filter).", show_default=False)],
    sample: Annotated[int | None, typer.Option(help="Replay this many candidates, drawn with --seed "
                                                    "(default: all).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the sample.")] = 0,
    report: Annotated[Path | None, typer.Option(help="Write the JSON report here (must not exist).")] = None,
    render: Annotated[Path | None, typer.Option(help="Write an mp4 of each replay into this directory.")] = None,
    tol: Annotated[float, typer.Option(help="Largest TCP tracking error that passes (m).")] = 0.02,
    parent: Annotated[Path | None, typer.Option(help="The dataset the anchors came from, when the sidecar lacks "
                                                     "anchor states.")] = None,
) -> None:
    """Replay candidates' joint trajectories on the MuJoCo FR3; the Replay Pass rate.

    Example: [bold]tacodata replay demo/kept --sample 16 --report replay.json --render replays/[/bold]
    """
    import tacodata.dataset as td
    from tacodata.dataset.write import check_target
    from tacodata.stages.replay import replay as run

    if report is not None:
        check_target(report)
    ds = td.open(cands)
    doc = run(ds, sample=sample, seed=seed, render_dir=render, tol_tracking=tol,
              parent=td.open(parent) if parent else None, progress=bar("replay"))
    if report is not None:
        tmp = report.with_name(f".{report.name}.tmp")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.rename(report)
    rows = [("replayed", str(doc["replayed"])), ("Replay Pass", f"{doc['passed']} ({doc['replay_pass_rate']:.0%})")]
    rows += [(f"  episode {r['episode_index']}", r["reason"]) for r in doc["candidates"] if not r["passed"]][:20]
    print_table("replay", rows)


def register(app: typer.Typer) -> None:
    app.command()(calibrate)
    app.command()(filter)
    app.command()(replay)

"""``tacodata calibrate`` and ``tacodata filter``: tactile bounds, validity and gain ranking."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import bar, print_stats, print_table


def calibrate(
    datasets: Annotated[list[Path], typer.Argument(help="Datasets with valid real trajectories of one task (the "
                                                        "annotated set, then any policy rollouts).",
                                                   show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Bounds JSON to write (must not exist).",
                                      show_default=False)],
    sources: Annotated[str, typer.Option(help="Comma-separated real sources to calibrate on (demo, rollout).")
                       ] = "demo,rollout",
    failures: Annotated[str, typer.Option(help="Failed episodes: whole (all real physics), before-onset (cut at "
                                               "their failure onset) or exclude.")] = "whole",
    quantile: Annotated[float, typer.Option(help="Robust quantile q: bounds from the q and 1−q quantiles.")] = 0.001,
    margin: Annotated[float, typer.Option(help="Widen each bound by this share of its magnitude.")] = 1.5,
    floor: Annotated[float, typer.Option(help="Added to every bound (N or N·m).")] = 0.05,
    window: Annotated[int, typer.Option(help="Frames per window of the noise (roughness) statistic.")] = 9,
    residual_margin: Annotated[float, typer.Option(help="Widen the spike bounds (on the cross-channel residual) "
                                                   "by this share.")] = 2.0,
    noise_factor: Annotated[float, typer.Option(help="Noise bound as a multiple of the real data's largest "
                                                "noise statistic.")] = 1.5,
) -> None:
    """Per-channel tactile bounds (value, change, spikes, noise, frozen runs) from valid real trajectories.

    Example: [bold]tacodata calibrate demo/source -o bounds.json[/bold]
    """
    import tacodata.dataset as td
    from tacodata.stages.calibrate import calibrate as run

    td.check_target(out, datasets)
    first, *more = (td.open(d) for d in datasets)
    doc = run(first, also=tuple(more), sources=tuple(s.strip() for s in sources.split(",") if s.strip()),
              failures=failures, quantile=quantile, margin=margin, floor=floor, window=window,
              residual_margin=residual_margin, noise_factor=noise_factor)
    td.atomic_write_text(out, json.dumps(doc, indent=2) + "\n", overwrite=False)
    rows = [(name, f"[{lo:8.3f}, {hi:8.3f}]  Δ ≤ {d:.3f}  spike ≤ {sp:.3f}") for name, lo, hi, d, sp in
            zip(doc["channels"], doc["min"], doc["max"], doc["max_change"], doc["max_spike"], strict=True)]
    src_doc = doc["source"]
    print_table(f"calibrate → {out} ({src_doc['episodes']} episodes, {src_doc['frames']} frames; "
                f"{', '.join(f'{k} {v}' for k, v in src_doc['by_kind'].items())})", rows)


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
    command_margin: Annotated[float, typer.Option(help="How far (m) the commanded TCP may leave the workspace box "
                                                       "(a press into contact).")] = 0.04,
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
    res, stats = filter_candidates(ds, out=out, bounds=doc, k2=k2, tau_p=tau_p, workspace=ws,
                                   command_margin=command_margin, parent=td.open(parent) if parent else None,
                                   progress=bar("filter"))
    verdicts = res.sidecar("verdicts")
    gains = [g for g, k in zip(verdicts["gain"].to_pylist(), verdicts["kept"].to_pylist(), strict=True) if k]
    rows = [("output", str(res.root)), ("candidates", str(stats.candidates)),
            ("kept", f"{stats.kept} (gain {min(gains):.3f} … {max(gains):.3f})")]
    rows += [(f"  {code.value}", f"{v} ({v / stats.candidates:.0%})") for code, v in stats.rejected.items()]
    print_table("filter: reasons", rows)
    print_stats("filter", stats)


def replay(
    cands: Annotated[Path, typer.Argument(help="Candidates dataset (e.g. the output of filter).", show_default=False)],
    sample: Annotated[int | None, typer.Option(help="Replay this many candidates, drawn with --seed "
                                                    "(default: all).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the sample.")] = 0,
    report: Annotated[Path | None, typer.Option(help="Write the JSON report here (must not exist).")] = None,
    render: Annotated[Path | None, typer.Option(help="Write an mp4 of each replay into this directory.")] = None,
    tol: Annotated[float, typer.Option(help="Largest TCP tracking error that passes (m).")] = 0.02,
    parent: Annotated[Path | None, typer.Option(help="The dataset the anchors came from (default: from lineage): "
                                                     "anchor states, and observation.sim_state for the scene.")] = None,
    scene: Annotated[str | None, typer.Option(help="Scene to replay in: a simulated task, or 'table' (the arm and "
                                                   "table alone). Default: the episode's task.")] = None,
    tactile_tol: Annotated[float, typer.Option(help="Tactile consistency: largest difference from the replayed "
                                                    "physics, as a share of each channel's range.")] = 0.05,
) -> None:
    """Replay candidates' joint trajectories on the MuJoCo FR3; the Replay Pass rate.

    Example: [bold]tacodata replay demo/kept --sample 16 --report replay.json --render replays/[/bold]
    """
    import tacodata.dataset as td
    from tacodata.stages.replay import replay as run

    if report is not None:
        td.check_target(report, [cands])
    ds = td.open(cands)
    doc = run(ds, sample=sample, seed=seed, render_dir=render, tol_tracking=tol,
              parent=td.open(parent) if parent else None, scene=scene, progress=bar("replay"),
              tactile_tol=tactile_tol)
    if report is not None:
        td.atomic_write_text(report, json.dumps(doc, indent=2) + "\n", overwrite=False)
    rows = [("scene", doc["scene"]), ("replayed", str(doc["replayed"])),
            ("Replay Pass", f"{doc['passed']} ({doc['replay_pass_rate']:.0%})")]
    tc = doc["tactile_check"]
    rows.append(("tactile check", f"{tc['checked']} checked, {tc['mismatched']} mismatched ({tc['note']})"
                 if tc["checked"] else tc["note"]))
    rows += [(f"  {code}", str(v)) for code, v in doc["failures"].items()]
    rows += [(f"  episode {r['episode_index']}", r["reason"]) for r in doc["candidates"] if not r["passed"]][:20]
    print_table("replay", rows)


def register(app: typer.Typer) -> None:
    app.command()(calibrate)
    app.command()(filter)
    app.command()(replay)

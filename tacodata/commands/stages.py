"""Stage commands: ``annotate``, ``progress``, ``anchor``, ``label``."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import bar, print_stats, print_table

In = Annotated[Path, typer.Argument(help="Input dataset version (never modified).", show_default=False)]
Out = Annotated[Path, typer.Option("-o", "--out", help="New dataset version to write (must not exist).",
                                   show_default=False)]


def _episode_summary(ds) -> list[tuple[str, str]]:
    side = ds.episodes_sidecar
    kinds = Counter(f"{s}/{o}" for s, o in zip(side["source"].to_pylist(), side["outcome"].to_pylist(), strict=True))
    return [("output", str(ds.root)), ("lineage id", ds.lineage["id"]),
            ("episodes", f"{ds.num_episodes} ({', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))})"),
            ("frames", str(ds.num_frames))]


def annotate(
    src: In,
    out: Out,
    keyframes: Annotated[Path | None, typer.Option(help="Keyframe JSON (schemas/keyframes.schema.json). "
                                                  "Default: the keyframes in the episodes sidecar.")] = None,
    subtasks: Annotated[int | None, typer.Option(help="Subtask count when using sidecar keyframes "
                                                 "(default: inferred from successful episodes).")] = None,
    outcomes: Annotated[Path | None, typer.Option(help="Outcomes JSON (schemas/outcomes.schema.json): mark "
                                                  "policy rollouts with success/failure only, no progress "
                                                  "target.")] = None,
) -> None:
    """Keyframes → the signed progress target column [bold]progress[/bold]; --outcomes: outcome-only rollouts.

    With --outcomes FILE, marks policy rollouts with their success/failure only (what each
    iteration of `tacodata run` reads); no progress target is written.

    Example: [bold]tacodata annotate demo/sim -o demo/annotated --keyframes keyframes.json[/bold]
    """
    import numpy as np

    import tacodata.dataset as td
    from tacodata.stages.annotate import annotate as run
    from tacodata.stages.annotate import load_keyframes

    ds = td.open(src)
    if outcomes is not None:
        from tacodata.errors import BadInput
        from tacodata.stages.annotate import load_outcomes
        from tacodata.stages.annotate import outcomes as mark

        if keyframes is not None:
            raise BadInput("give --keyframes (an annotated set) or --outcomes (rollouts), not both")
        res = mark(ds, load_outcomes(outcomes), out=out, where=str(outcomes))
        print_table("annotate --outcomes", _episode_summary(res))
        print_stats("outcomes", res.stats)
        return
    kf = load_keyframes(keyframes) if keyframes else None
    res = run(ds, kf, out=out, subtasks=subtasks, where=str(keyframes) if keyframes else "keyframes",
              progress=bar("annotate"))
    p = res.column("progress")
    side = res.episodes_sidecar
    print_table("annotate", _episode_summary(res) + [
        ("subtasks", str(res.lineage["params"]["subtasks"])),
        ("failures with onset", str(sum(1 for o in side["failure_onset"].to_pylist() if o >= 0))),
        ("progress range", f"{float(np.min(p)):.3f} … {float(np.max(p)):.3f}"),
    ])
    print_stats("annotate", res.stats)


def progress(
    src: In,
    out: Out,
    model: Annotated[str, typer.Option("--model", help="Progress backend spec, e.g. 'oracle' or 'idvm:CKPT'.")],
) -> None:
    """The value model's estimate as the column [bold]progress_pred[/bold].

    Example: [bold]tacodata progress demo/annotated --model oracle -o demo/progress[/bold]
    """
    import tacodata.dataset as td
    from tacodata.backends import ProgressModel, resolve
    from tacodata.stages.progress import progress as run

    ds = td.open(src)
    backend = resolve(model, ProgressModel)
    res = run(ds, backend, out=out, spec=model, progress=bar(f"progress ({model})"))
    print_table("progress", _episode_summary(res) + [("model", model),
                                                      ("columns", ", ".join(c for c in ("progress_pred", "action_pred")
                                                                            if c in res.features))])
    print_stats("progress", res.stats)


def anchor(
    src: In,
    out: Out,
    column: Annotated[str, typer.Option(help="Progress column to read.")] = "progress_pred",
    window: Annotated[int, typer.Option("--window", help="Window Δ in frames.")] = 5,
    eps: Annotated[float, typer.Option("--eps", help="Threshold ε on the progress gain over the window.")] = 0.01,
    max_anchors: Annotated[int, typer.Option("--max-anchors", help="At most this many anchors per episode.")] = 10,
) -> None:
    """Recognize failure-adjacent states: anchors and the estimated onset t* of failed rollouts.

    Example: [bold]tacodata anchor demo/progress -o demo/anchored --window 5 --eps 0.01[/bold]
    """
    import tacodata.dataset as td
    from tacodata.stages.anchor import anchor as run

    ds = td.open(src)
    res = run(ds, out=out, column=column, window=window, eps=eps, max_anchors=max_anchors, progress=bar("anchor"))
    anchors = res.sidecar("anchors")
    side = res.episodes_sidecar.to_pylist()
    failed = [r for r in side if r["source"] == "rollout" and r["outcome"] == "failure"]
    per = Counter(anchors["episode_index"].to_pylist())
    counts = [per.get(r["episode_index"], 0) for r in failed]
    empty = sum(1 for c in counts if c == 0)
    rows = [("failed rollouts", str(len(failed))), ("anchors", str(anchors.num_rows)),
            ("anchors per failed rollout", f"{min(counts, default=0)}–{max(counts, default=0)} "
                                           f"(mean {anchors.num_rows / max(1, len(failed)):.1f})"),
            ("with no anchor (all y=0)", str(empty))]
    with_truth = [(r["estimated_onset"], r["failure_onset"]) for r in failed if r["estimated_onset"] >= 0
                  and r["failure_onset"] >= 0]
    if with_truth:
        err = sum(abs(a - b) for a, b in with_truth) / len(with_truth)
        rows.append(("|t* − annotated onset|", f"mean {err:.1f} frames over {len(with_truth)} episodes"))
    print_table("anchor", _episode_summary(res) + [("column / Δ / ε", f"{column} / {window} / {eps:g}")] + rows)
    print_stats("anchor", res.stats)


def label(
    src: In,
    out: Out,
    corrections: Annotated[Path | None, typer.Option(help="Retained corrections (the output of filter): "
                                                    "write the aggregated training set.")] = None,
    ratio: Annotated[str | None, typer.Option(help="1:N caps imagined frames at N × the real frames.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the subsampling under --ratio.")] = 0,
    onsets: Annotated[str, typer.Option(help="t* of failed rollouts: 'anchor' (the anchor stage's estimate) or "
                                             "'annotated' (the annotated failure_onset of an annotated set).")
                      ] = "anchor",
    before_onset: Annotated[int, typer.Option(help="y of a failed rollout's frames before t*: 1 (the paper's) or 0 "
                                                   "(the whole failed rollout negative).")] = 1,
) -> None:
    """Binary advantage labels ([bold]advantage[/bold]) for CFG-RL; with --corrections, the training set.

    Example: [bold]tacodata label demo/anchored --corrections demo/kept --ratio 1:1 -o demo/train[/bold]
    """
    import numpy as np

    import tacodata.dataset as td
    from tacodata.stages.label import label as run
    from tacodata.stages.label import parse_ratio

    ds = td.open(src)
    corr = td.open(corrections) if corrections else None
    res = run(ds, out=out, corrections=corr, ratio=parse_ratio(ratio), seed=seed, onsets=onsets,
              before_onset=before_onset)
    y = res.column("advantage")
    src_of_frame = np.repeat(np.array(res.episodes_sidecar["source"].to_pylist()), res.lengths)
    rows = [("label balance", f"y=1 {int(y.sum())} ({y.mean():.0%}), y=0 {int(len(y) - y.sum())}")]
    if corr is not None:
        imagined = int((src_of_frame == "imagined").sum())
        rows.append(("imagined / real frames", f"{imagined} / {len(y) - imagined}"))
        dropped = res.lineage["params"].get("dropped_columns")
        if dropped:
            rows.append(("columns not carried", ", ".join(dropped)))
    print_table("label", _episode_summary(res) + rows)
    print_stats("label", res.stats)


def register(app: typer.Typer) -> None:
    for fn in (annotate, progress, anchor, label):
        app.command()(fn)

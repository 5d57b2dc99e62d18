"""The demo job (CONTRACT §6): data from the embedded default, then every stage that exists.

Versions are written side by side under the output directory, each a complete LeRobot dataset:
``source → annotated → progress → anchored → labelled``.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

from tacodata.dataset.write import check_target


def _make_source(out: Path, quick: bool, seed: int):
    """The embedded default's data: the simulated FR3 wiping a whiteboard (tacodata.sim)."""
    from tacodata.sim import generate

    if quick:
        return generate("wipe_whiteboard", out, demos=2, rollouts=4, seed=seed, size=64, length=30, progress=False)
    return generate("wipe_whiteboard", out, demos=8, rollouts=16, seed=seed, size=96, progress=False)


def run_demo(out: Path, *, quick: bool = False, seed: int = 0) -> dict:
    from rich.console import Console
    from rich.table import Table

    import tacodata.dataset as td
    from tacodata.backends import resolve
    from tacodata.stages.anchor import anchor
    from tacodata.stages.annotate import annotate
    from tacodata.stages.label import label
    from tacodata.stages.progress import progress

    con = Console(stderr=True)
    out = Path(out)
    check_target(out)
    t0 = time.perf_counter()
    versions: list[tuple[str, td.Dataset, str]] = []
    with con.status("embedded default: simulating the FR3 (MuJoCo)"):
        src = _make_source(out / "source", quick, seed)
    side = src.episodes_sidecar.to_pylist()
    kinds = Counter((r["source"], r["outcome"]) for r in side)
    n_roll = sum(v for (s, _), v in kinds.items() if s == "rollout")
    versions.append(("source", src, f"{kinds[('demo', 'success')]} demos, {n_roll} rollouts "
                                    f"({kinds[('rollout', 'success')]} succeed)"))
    with con.status("annotate: progress targets from the simulator's keyframes"):
        ann = annotate(src, out=out / "annotated")
    versions.append(("annotated", ann, "progress target from keyframes"))
    with con.status("progress: oracle value model"):
        prog = progress(ann, resolve("oracle"), out=out / "progress", spec="oracle")
    versions.append(("progress", prog, "progress_pred (oracle backend)"))
    with con.status("anchor: failure-adjacent states"):
        anc = anchor(prog, out=out / "anchored", window=3, eps=0.01, max_anchors=10)
    n_anchors = anc.sidecar("anchors").num_rows
    failed = kinds[("rollout", "failure")]
    versions.append(("anchored", anc, f"{n_anchors} anchors in {failed} failed rollouts"))
    with con.status("label: advantage labels"):
        lab = label(anc, out=out / "labelled")
    y = lab.column("advantage")
    versions.append(("labelled", lab, f"advantage y=1 on {y.mean():.0%} of {len(y)} frames"))

    with con.status("view: saving a Rerun recording"):
        from viewer import write_recording

        write_recording(lab.root, out / "tacodata-demo.rrd")
    versions.append(("recording", lab, f"Rerun: {out / 'tacodata-demo.rrd'} (open with `rerun` or tacodata view)"))

    summary = {
        "episodes": src.num_episodes, "frames": src.num_frames, "demos": kinds[("demo", "success")],
        "rollouts": n_roll, "rollout_success_rate": kinds[("rollout", "success")] / max(1, n_roll),
        "anchors": n_anchors, "label_positive_share": float(y.mean()),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    table = Table(title=f"tacodata demo → {out}", title_justify="left")
    for col in ("version", "lineage id", "what"):
        table.add_column(col)
    for name, ds, what in versions:
        table.add_row(name, ds.lineage["id"], what)
    Console().print(table)
    con.print(f"rollout success rate {summary['rollout_success_rate']:.0%}; done in {summary['seconds']} s. "
              f"Next: tacodata info {out / 'labelled'}  ·  tacodata log {out / 'labelled'}")
    return summary

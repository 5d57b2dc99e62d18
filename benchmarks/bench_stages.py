"""annotate + anchor + label on a large dataset, against reading and writing its parquet once.

Target (issue 4): the three stages under 3x the time of one pyarrow read + write of the same
data parquet. The dataset has no camera (video does not enter these stages; it is hard-linked).

    uv run python benchmarks/bench_stages.py [--episodes 1000 --frames 300]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq


def build(root: Path, episodes: int, frames: int):
    import tacodata.dataset as td
    from tacodata import synthetic

    feats = {k: v for k, v in synthetic.features(16).items() if k != synthetic.CAMERA}
    eps = []
    for cols, task, side in synthetic.episodes(episodes // 4, episodes - episodes // 4, length=frames, size=16,
                                               seed=0):
        cols.pop(synthetic.CAMERA)
        eps.append(td.Episode(cols, task, side))
    return td.append_episodes(None, eps, root, stage="bench", fps=10, features=feats, robot_type="fr3")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import tacodata.dataset as td
    from tacodata.stages.anchor import anchor
    from tacodata.stages.annotate import annotate
    from tacodata.stages.label import label

    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        work = Path(tmp)
        src = build(work / "src", args.episodes, args.frames)

        t = time.perf_counter()
        for i, path in enumerate(src.data_files):
            pq.write_table(pq.read_table(path), work / f"copy-{i}.parquet")
        t_pyarrow = time.perf_counter() - t

        timings = {}
        t = time.perf_counter()
        a = annotate(td.open(src.root), out=work / "annotated")
        timings["annotate"] = time.perf_counter() - t
        t = time.perf_counter()
        b = anchor(td.open(a.root), out=work / "anchored", column="progress", window=5, eps=0.01)
        timings["anchor"] = time.perf_counter() - t
        t = time.perf_counter()
        c = label(td.open(b.root), out=work / "labelled")
        timings["label"] = time.perf_counter() - t
        total = sum(timings.values())
        y = c.column("advantage")
        results = {"episodes": args.episodes, "frames": src.num_frames, "pyarrow_read_write_s": t_pyarrow,
                   **{f"{k}_s": v for k, v in timings.items()}, "stages_total_s": total,
                   "ratio_to_pyarrow": total / t_pyarrow, "anchors": b.sidecar("anchors").num_rows,
                   "label_positive_share": float(np.mean(y))}
    print(json.dumps(results, indent=2))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

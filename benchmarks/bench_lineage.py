"""Lineage cost of a column stage: a dataset with >= 3 GB of video against the same dataset
without it, in one run (issue 14, item 7).

Two datasets with the same episodes and numeric columns are written by tacodata (so each has a
manifest); one has a 640x480 camera of noise encoded losslessly (~3 GB, never touched by the
stage and hard-linked into its output), the other a 32x32 grey camera. The stage is
``with_columns`` adding one float32 column, timed inside a fresh Python process each time (no
in-process digest cache), ``--repeat`` interleaved runs; wall time (min and median) and CPU time
(median; what a busy machine disturbs least) are reported. A third variant runs on the big dataset
with its manifest moved away, which is what every stage cost before manifests: each byte of the
linked video is read and hashed again.

    uv run python benchmarks/bench_lineage.py [--episodes 56 --frames 100 --repeat 11 --workdir DIR]

The page cache is warm (the video was just written); a cold cache only slows the variant that
reads the video.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")

CAMERA = "observation.images.front"
H264_LOSSLESS = {"video.codec": "h264", "video.pix_fmt": "yuv420p", "video.crf": 0, "video.preset": "ultrafast",
                 "video.g": 30}
CHILD = """
import sys, time
import numpy as np
import tacodata.dataset as td
src = td.open(sys.argv[1])
t, c = time.perf_counter(), time.process_time()
td.with_columns(src, {"progress": np.linspace(0, 1, src.num_frames, dtype=np.float32)}, sys.argv[2], stage="annotate")
print(time.perf_counter() - t, time.process_time() - c)
"""


def build(root: Path, episodes: int, frames: int, big: bool) -> None:
    import tacodata.dataset as td

    rng = np.random.default_rng(0)
    size = (480, 640) if big else (32, 32)
    video = (rng.integers(0, 256, (frames, *size, 3), dtype=np.uint8) if big
             else np.full((frames, *size, 3), 128, np.uint8))  # one array, shared by every episode
    features = {"observation.state": {"dtype": "float32", "shape": [8]},
                "action": {"dtype": "float32", "shape": [7]},
                CAMERA: {"dtype": "video", "shape": [*size, 3]}}
    eps = [td.Episode({"observation.state": rng.standard_normal((frames, 8)).astype(np.float32),
                       "action": rng.standard_normal((frames, 7)).astype(np.float32), CAMERA: video},
                      task="bench") for _ in range(episodes)]
    td.append_episodes(None, eps, root, stage="bench", fps=30, features=features, video_info=H264_LOSSLESS)


def video_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*.mp4"))


def stage_seconds(src: Path, out: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of the stage in a fresh process."""
    res = subprocess.run([sys.executable, "-c", CHILD, str(src), str(out)], capture_output=True, text=True,
                         check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    shutil.rmtree(out)
    wall, cpu = res.stdout.strip().splitlines()[-1].split()
    return float(wall), float(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=56)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=11)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    from tacodata.dataset.layout import MANIFEST

    work = Path(tempfile.mkdtemp(prefix="bench_lineage_", dir=args.workdir))
    try:
        t = time.perf_counter()
        build(work / "small", args.episodes, args.frames, big=False)
        build(work / "big", args.episodes, args.frames, big=True)
        print(f"built in {time.perf_counter() - t:.1f} s: video {video_bytes(work / 'small') / 1e6:.2f} MB "
              f"vs {video_bytes(work / 'big') / 1e9:.2f} GB, {args.episodes * args.frames} frames each")
        times: dict[str, list[tuple[float, float]]] = {"small": [], "big": [], "big, no manifest": []}
        manifest, aside = work / "big" / MANIFEST, work / "manifest.aside"
        for i in range(args.repeat):
            times["small"].append(stage_seconds(work / "small", work / f"out-s{i}"))
            times["big"].append(stage_seconds(work / "big", work / f"out-b{i}"))
            if i >= 3:  # seconds each: three runs are enough to see it
                continue
            manifest.rename(aside)
            try:
                times["big, no manifest"].append(stage_seconds(work / "big", work / f"out-n{i}"))
            finally:
                aside.rename(manifest)
        summary = {k: {"wall_min": min(w for w, _ in v), "wall_median": statistics.median(w for w, _ in v),
                       "cpu_median": statistics.median(c for _, c in v)} for k, v in times.items()}
        for k, v in summary.items():
            print(f"{k:18s} wall min {v['wall_min']:.3f} s, median {v['wall_median']:.3f} s; "
                  f"CPU median {v['cpu_median']:.3f} s   (runs: {', '.join(f'{w:.3f}' for w, _ in times[k])})")
        for stat in ("wall_min", "wall_median", "cpu_median"):
            print(f"{stat}: big / small {summary['big'][stat] / summary['small'][stat]:.2f}x (goal <= 1.2x); "
                  f"without manifests {summary['big, no manifest'][stat] / summary['small'][stat]:.1f}x")
        print(json.dumps({"video_gb": video_bytes(work / "big") / 1e9, "summary": summary, "runs": times}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

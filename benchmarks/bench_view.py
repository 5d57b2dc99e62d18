"""Benchmark: ``tacodata view --save`` against lerobot-dataset-viz on the same episode.

lerobot-dataset-viz (lerobot 0.6.1, ``lerobot.scripts.lerobot_dataset_viz.visualize_dataset``)
loads the episode with ``LeRobotDataset`` + a torch ``DataLoader``, decodes every frame and logs
it as an uncompressed ``rr.Image``, with per-frame ``rr.Scalars`` for action and state. We call
that function itself (``mode="local", save=True``), so its path is measured exactly as shipped.
tacodata logs the episode's mp4 as one ``AssetVideo`` plus ``VideoFrameReference`` rows and the
columns with ``send_columns``.

The episode is synthetic (``tacodata.synthetic``) with a camera-like texture and sensor noise so
the mp4 has a realistic size; it is written through ``tacodata.dataset`` with lerobot's default
AV1 settings, one episode per mp4 file ("the episode's mp4").

    uv run python benchmarks/bench_view.py [--size 224] [--length 300] [--repeat 3] [--out RESULTS.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def make_dataset(root: Path, *, size: int, length: int, fps: int, episodes: int = 1) -> Path:
    import tacodata.dataset as td
    from tacodata import synthetic

    rng = np.random.default_rng(0)
    texture = rng.integers(0, 60, (size + 16, size + 16, 3), dtype=np.int16)
    eps = []
    for e in range(episodes):
        cols, side = synthetic.episode(rng, length, size, fail=bool(e % 2))
        frames = cols[synthetic.CAMERA].astype(np.int16)
        shake = np.cumsum(rng.integers(-1, 2, (length, 2)), axis=0).clip(-8, 8) + 8
        for i in range(length):  # a textured table seen by a slightly shaking camera, plus sensor noise
            dy, dx = shake[i]
            frames[i] = frames[i] - 30 + texture[dy:dy + size, dx:dx + size] + rng.normal(0, 3, (size, size, 3))
        cols[synthetic.CAMERA] = frames.clip(0, 255).astype(np.uint8)
        eps.append(td.Episode(cols, "press and slide the eraser across the mark", {**side, "source": "rollout"}))
    td.append_episodes(None, eps, root, stage="bench", params={}, fps=fps, features=synthetic.features(size),
                       robot_type="fr3", sidecars={"robot.json": synthetic.ROBOT_JSON})
    return root


def run_tacodata(root: Path, out: Path, episode: int) -> float:
    from viewer import write_recording

    t0 = time.perf_counter()
    write_recording(root, out, episodes=[episode])
    return time.perf_counter() - t0


def run_lerobot(root: Path, outdir: Path, episode: int, num_workers: int) -> tuple[float, Path]:
    """lerobot-dataset-viz's own function, as its CLI calls it with ``--save 1``."""
    import rerun as rr
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts.lerobot_dataset_viz import visualize_dataset

    from tacodata._quiet import quiet_video_stack, video_backend

    quiet_video_stack()
    t0 = time.perf_counter()
    dataset = LeRobotDataset("bench/view", root=root, episodes=[episode], video_backend=video_backend())
    path = visualize_dataset(dataset, episode, batch_size=32, num_workers=num_workers, mode="local",
                             save=True, output_dir=outdir)
    rr.disconnect()  # flush the global recording into the file before stopping the clock
    return time.perf_counter() - t0, Path(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--length", type=int, default=300)
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--num-workers", type=int, default=0, help="DataLoader workers for lerobot's path")
    ap.add_argument("--out", type=Path, default=None, help="write a Markdown results section here")
    args = ap.parse_args()

    import lerobot
    import lerobot.scripts.lerobot_dataset_viz  # noqa: F401 - imports (torch, lerobot) are not timed
    import rerun as rr

    import tacodata.dataset as td
    import viewer  # noqa: F401

    tmp = Path(tempfile.mkdtemp(prefix="bench-view-"))
    rows, notes = [], []
    try:
        for scenario, n_eps, ep in (("own mp4", 1, 0), ("packed mp4 (5 episodes)", 5, 2)):
            root = make_dataset(tmp / f"ds{n_eps}", size=args.size, length=args.length, fps=args.fps,
                                episodes=n_eps)
            ds = td.open(root)
            mp4 = ds.video_path(ds.camera_keys[0], ep)[0]
            share = mp4.stat().st_size * ds.lengths[ep] / ds.num_frames  # the episode's part of the file
            ours, theirs, ours_size, theirs_size = [], [], 0, 0
            for r in range(args.repeat):
                out = tmp / f"tacodata-{n_eps}-{r}.rrd"
                ours.append(run_tacodata(root, out, ep))
                ours_size = out.stat().st_size
                secs, path = run_lerobot(root, tmp / f"lerobot-{n_eps}-{r}", ep, args.num_workers)
                theirs.append(secs)
                theirs_size = path.stat().st_size
                print(f"{scenario} run {r}: tacodata {ours[-1]:.3f} s {ours_size / 1e6:.2f} MB | "
                      f"lerobot-dataset-viz {secs:.2f} s {theirs_size / 1e6:.1f} MB")
            t_ours, t_theirs = statistics.median(ours), statistics.median(theirs)
            rows += [
                f"| {scenario} | lerobot-dataset-viz (`visualize_dataset`, per-frame `rr.Image`) | {t_theirs:.2f} | "
                f"{theirs_size / 1e6:.1f} | {theirs_size / share:.1f}× |",
                f"| {scenario} | tacodata (`AssetVideo` + `VideoFrameReference`, `send_columns`) | {t_ours:.3f} | "
                f"{ours_size / 1e6:.3f} | {ours_size / share:.2f}× |",
            ]
            notes.append(f"* {scenario}: speed-up **{t_theirs / t_ours:.0f}×** (target ≥ 20×); tacodata's file is "
                         f"**{ours_size / share:.2f}×** the episode's mp4 bytes ({share / 1e6:.3f} MB; target ≤ 1.5×), "
                         f"lerobot-dataset-viz's {theirs_size / ours_size:.0f}× larger than tacodata's. Runs (s): "
                         f"tacodata {', '.join(f'{x:.3f}' for x in ours)}; lerobot-dataset-viz "
                         f"{', '.join(f'{x:.2f}' for x in theirs)}.")
        lines = [
            "## `tacodata view` vs lerobot-dataset-viz (one episode to a .rrd file)",
            "",
            f"Episode: {args.length} frames at {args.fps} fps, {args.size}×{args.size} AV1 (lerobot's default "
            "encoder settings), 12-D tactile, 8-D state, 7-D action. \"own mp4\": the dataset holds just this "
            "episode, so its mp4 file is the episode's. \"packed mp4\": five such episodes share one mp4, as "
            "LeRobot v3.0 stores them, and episode 2 is shown; its mp4 bytes are its share of the file "
            "(file size × its frames / all frames); tacodata copies the episode's packets into a clip, "
            "lerobot-dataset-viz decodes just that episode. "
            f"Median of {args.repeat} runs, each from opening the dataset to the closed .rrd file "
            "(imports not timed). "
            f"Machine: {os.cpu_count()} CPU cores, {platform.machine()}, Python {platform.python_version()}, "
            f"rerun-sdk {rr.__version__}, lerobot {lerobot.__version__}; lerobot DataLoader "
            f"num_workers={args.num_workers}, batch_size=32.",
            "",
            "| video | path | time (s) | .rrd (MB) | .rrd / episode's mp4 bytes |",
            "|---|---|---:|---:|---:|",
            *rows,
            "",
            *notes,
            "",
            "Reproduce: `uv run python benchmarks/bench_view.py "
            f"--size {args.size} --length {args.length} --fps {args.fps} --repeat {args.repeat}`.",
        ]
        text = "\n".join(lines) + "\n"
        print(text)
        if args.out:
            args.out.write_text(text)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

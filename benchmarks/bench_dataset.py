"""Dataset-layer benchmarks, ours against lerobot's own code paths on the same data, same run.

1. Add one float32 column to a 100-episode x 300-frame dataset with a camera:
   ``tacodata.dataset.with_columns`` vs ``lerobot.datasets.dataset_tools.add_features``
   (which leaves stats for the new column out; ours writes them).
2. Append 10 episodes of 300 frames at 224x224: ``tacodata.dataset.append_episodes`` vs
   ``LeRobotDataset.resume`` + ``add_frame``/``save_episode``/``finalize``. Both outputs are
   loaded with lerobot afterwards.

    uv run python benchmarks/bench_dataset.py [--episodes 100 --frames 300 --append-size 224]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def synth_episodes(n: int, length: int, size: int, seed: int):
    import tacodata.dataset as td
    from tacodata import synthetic

    return [td.Episode(cols, task, side) for cols, task, side in
            synthetic.episodes(n // 3, n - n // 3, length=length, size=size, seed=seed)]


def build_base(root: Path, episodes: int, frames: int, size: int):
    import tacodata.dataset as td
    from tacodata import synthetic

    eps = synth_episodes(episodes, frames, size, 0)
    return td.append_episodes(None, eps, root, stage="bench", fps=10, features=synthetic.features(size),
                              robot_type="fr3")


def bench_add_column(work: Path, episodes: int, frames: int, size: int, repeat: int) -> dict:
    from lerobot.datasets.dataset_tools import add_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import tacodata.dataset as td
    from tacodata._quiet import video_backend

    base = build_base(work / "base", episodes, frames, size)
    values = np.random.default_rng(0).uniform(-1, 1, base.num_frames).astype(np.float32)

    # Best of `repeat` runs for each side: the machine's other load only ever adds time.
    t_ours, t_lr = float("inf"), float("inf")
    for i in range(repeat):
        t = time.perf_counter()
        ours = td.with_columns(td.open(base.root), {"progress": values}, work / f"ours{i}", stage="bench")
        t_ours = min(t_ours, time.perf_counter() - t)

        t = time.perf_counter()  # both sides start from the path: open, add, write
        lr = LeRobotDataset("bench/base", root=base.root, video_backend=video_backend())
        add_features(lr, {"progress": (values.reshape(-1, 1), {"dtype": "float32", "shape": (1,), "names": None})},
                     output_dir=work / f"lerobot{i}", repo_id="bench/lerobot")
        t_lr = min(t_lr, time.perf_counter() - t)

    np.testing.assert_array_equal(ours.column("progress"), values)
    check = LeRobotDataset("bench/ours", root=ours.root, video_backend=video_backend())
    assert float(check[base.num_frames - 1]["progress"]) == float(values[-1])
    return {"frames": base.num_frames, "episodes": episodes, "tacodata_s": t_ours, "lerobot_s": t_lr,
            "speedup": t_lr / t_ours,
            "lerobot_wrote_stats": "progress" in json.loads((work / "lerobot0/meta/stats.json").read_text()),
            "tacodata_wrote_stats": "progress" in json.loads((ours.root / "meta/stats.json").read_text())}


def bench_append(work: Path, episodes: int, frames: int, size: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import tacodata.dataset as td
    from tacodata._quiet import quiet_video_stack, video_backend

    quiet_video_stack()
    base = build_base(work / "abase", 2, 30, size)
    eps = synth_episodes(episodes, frames, size, 1)

    t = time.perf_counter()
    ours = td.append_episodes(td.open(base.root), eps, work / "aours", stage="bench")
    t_ours = time.perf_counter() - t

    shutil.copytree(base.root, work / "alerobot")
    t = time.perf_counter()
    lr = LeRobotDataset.resume("bench/append", root=work / "alerobot", video_backend=video_backend())
    for ep in eps:
        for i in range(ep.length):
            lr.add_frame({**{k: v[i] for k, v in ep.columns.items()}, "task": ep.task})
        lr.save_episode()
    lr.finalize()
    t_lr = time.perf_counter() - t

    n = ours.num_frames
    a = LeRobotDataset("bench/aours", root=ours.root, video_backend=video_backend())
    b = LeRobotDataset("bench/alerobot", root=work / "alerobot", video_backend=video_backend())
    assert len(a) == len(b) == n
    diff = float((a[n - 1]["observation.images.front"] - b[n - 1]["observation.images.front"]).abs().mean())
    return {"episodes": episodes, "frames_each": frames, "size": size, "tacodata_s": t_ours, "lerobot_s": t_lr,
            "speedup": t_lr / t_ours, "tacodata_fps": episodes * frames / t_ours,
            "lerobot_fps": episodes * frames / t_lr, "last_frame_mean_abs_diff": diff}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", type=int, default=64, help="camera size of the add-column dataset")
    ap.add_argument("--append-episodes", type=int, default=10)
    ap.add_argument("--append-frames", type=int, default=300)
    ap.add_argument("--append-size", type=int, default=224)
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs (add-column)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        work = Path(tmp)
        results = {"add_column": bench_add_column(work, args.episodes, args.frames, args.size, args.repeat),
                   "append": bench_append(work, args.append_episodes, args.append_frames, args.append_size)}
    print(json.dumps(results, indent=2))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

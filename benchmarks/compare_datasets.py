"""Are two dataset versions the same data? Features, episode count, per-episode lengths, every
per-frame column (pyarrow, value for value) and the episodes sidecar; video frames optionally.

    uv run python benchmarks/compare_datasets.py /tmp/A-before/iter-1/train /tmp/A-after/iter-1/train

Prints one line per check and exits 1 on the first difference (for refactors that must not
change behaviour: the demo's final training set before and after).
"""

from __future__ import annotations

import sys

import numpy as np
import pyarrow as pa

import tacodata.dataset as td


def differences(a_path: str, b_path: str, frames: bool = False) -> list[str]:
    a, b = td.open(a_path), td.open(b_path)
    out = []
    if a.features != b.features:
        out.append(f"features differ: {sorted(set(a.features) ^ set(b.features)) or 'same names, other specs'}")
    if a.num_episodes != b.num_episodes:
        out.append(f"episodes: {a.num_episodes} vs {b.num_episodes}")
    elif not np.array_equal(a.lengths, b.lengths):
        out.append(f"episode lengths differ: {a.lengths.tolist()} vs {b.lengths.tolist()}")
    for name, spec in a.features.items():
        if spec["dtype"] == "video" or name not in b.features:
            continue
        va, vb = a.column(name), b.column(name)
        ca, cb = (pa.array(v.reshape(len(v), -1).tolist()) for v in (va, vb))
        if va.dtype != vb.dtype or not ca.equals(cb):
            out.append(f"column {name} differs")
    if not a.episodes_sidecar.equals(b.episodes_sidecar):
        out.append("episodes sidecar differs")
    if frames and not out:
        for cam in a.camera_keys:
            for e in range(a.num_episodes):
                if not np.array_equal(a.frames(e, cam), b.frames(e, cam)):
                    out.append(f"{cam} episode {e}: decoded frames differ")
    return out


def main(argv: list[str]) -> int:
    frames = "--frames" in argv
    paths = [p for p in argv if p != "--frames"]
    if len(paths) != 2:
        print(__doc__)
        return 2
    a = td.open(paths[0])
    diffs = differences(*paths, frames=frames)
    print(f"{paths[0]} vs {paths[1]}: {a.num_episodes} episodes, {a.num_frames} frames, "
          f"{sum(1 for s in a.features.values() if s['dtype'] != 'video')} data columns"
          + (f", {len(a.camera_keys)} camera(s) decoded" if frames else ""))
    for d in diffs:
        print("DIFFERENT:", d)
    if not diffs:
        print("same: features, episode count, per-episode lengths, every data column, episodes sidecar"
              + (", video frames" if frames else ""))
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

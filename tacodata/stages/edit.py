"""select, split and merge: episode edits that keep tacodata's sidecars and lineage.

lerobot's own ``lerobot-edit-dataset`` keeps the per-frame columns but drops ``meta/tacodata/``
(sources, outcomes, keyframes, onsets, lineage); these do the same edits through the dataset
layer, which filters and renumbers every sidecar with the episodes (docs/dataset.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.errors import BadInput
from tacodata.stats import Skip, Stats

INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


# ---- kernels ------------------------------------------------------------------------------------------
def parse_episodes(text: str, n: int) -> list[int]:
    """``"0,2,5-9"`` → [0, 2, 5, 6, 7, 8, 9]; every index inside 0..n-1."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise BadInput(f"--episodes: {part!r} is not an index or a range a-b") from None
    bad = [e for e in out if not 0 <= e < n]
    if bad:
        raise BadInput(f"--episodes: episode {bad[0]} is not in the dataset (0..{n - 1})")
    if not out:
        raise BadInput("--episodes: no episode given")
    return sorted(set(out))


def matching(side: list[dict], source: str | None, outcome: str | None) -> list[int]:
    return [r["episode_index"] for r in side
            if (source is None or r["source"] == source) and (outcome is None or r["outcome"] == outcome)]


def split_indices(side: list[dict], val: float, seed: int) -> tuple[list[int], list[int]]:
    """A seeded split stratified by (source, outcome): each group gives round(val × size) episodes
    to the second part, at least one where the group has two or more."""
    if not 0 < val < 1:
        raise BadInput(f"--val must lie strictly between 0 and 1, got {val}")
    rng = np.random.default_rng(seed)
    groups: dict[tuple[str, str], list[int]] = {}
    for r in side:
        groups.setdefault((r["source"], r["outcome"]), []).append(r["episode_index"])
    second: list[int] = []
    for key in sorted(groups):
        eps = groups[key]
        k = int(round(val * len(eps)))
        if len(eps) >= 2:
            k = min(max(k, 1), len(eps) - 1)
        second.extend(int(e) for e in rng.permutation(eps)[:k])
    first = sorted(set(r["episode_index"] for r in side) - set(second))
    if not first or not second:
        raise BadInput(f"cannot split {len(side)} episode(s) into two non-empty parts with --val {val}")
    return first, sorted(second)


# ---- stages -------------------------------------------------------------------------------------------
def select(src, episodes: list[int], *, out: Path):
    src.require_sidecar("select")
    stats = Stats({"episodes": len(episodes)}, {Skip.NOT_SELECTED: src.num_episodes - len(episodes)})
    return td.select_episodes(src, episodes, out, stage="select", params={"episodes": episodes}, stage_stats=stats)


def split(src, *, out: Path, val: float, seed: int = 0):
    """``out/train`` and ``out/val``; returns both."""
    side = src.require_sidecar("split").to_pylist()
    first, second = split_indices(side, val, seed)
    out = Path(out)
    td.check_target(out, [src])
    with td.staged_dir(out) as tmp:
        parts = []
        for part, (mine, other) in {"train": (first, second), "val": (second, first)}.items():
            parts.append(td.select_episodes(
                src, mine, tmp / part, stage="split", params={"part": part, "val": val, "seed": seed, "episodes": mine},
                stage_stats=Stats({"episodes": len(mine)}, {Skip.OTHER_PART: len(other)})))
        a, b = parts
    return td.open(out / a.root.name), td.open(out / b.root.name)


def merge(parts: list, *, out: Path):
    """One dataset with every episode of each part, in order; the non-video features all parts share."""
    if len(parts) < 2:
        raise BadInput("merge needs at least two datasets")
    for p in parts:
        p.require_sidecar("merge")
    first = parts[0]
    keep = [k for k in first.features if first.features[k]["dtype"] != "video" and k not in INDEX_COLUMNS
            and all(k in p.features for p in parts[1:])]
    dropped = sorted({k for p in parts for k in p.features if k not in keep and k not in INDEX_COLUMNS
                      and p.features[k]["dtype"] != "video"})
    stats = Stats({"inputs": len(parts), "episodes": sum(p.num_episodes for p in parts),
                   "frames": sum(p.num_frames for p in parts), "columns not carried": len(dropped)})
    return td.concatenate([(p, {}) for p in parts], out, stage="merge", keep=keep,
                          params={"inputs": [str(p.root) for p in parts], "dropped_columns": dropped},
                          stage_stats=stats)

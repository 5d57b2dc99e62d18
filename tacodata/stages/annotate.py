"""annotate: subtask keyframes → the signed progress target ``progress`` (CONTRACT §4).

Progress p̄ is the piecewise-linear interpolation through (0, 0) and (k_j, v_j), with
v_j = j / subtasks unless a keyframe gives its value, held after the last keyframe. In a failed
episode the target is negated from the failure onset on: progress[t] = −p̄[t] for t ≥ onset
(the paper's Section 3.1).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.dataset.sidecar import rows_to_table
from tacodata.errors import TacoError
from tacodata.stats import Stats


@dataclass(frozen=True)
class EpisodeKeyframes:
    """One episode's annotation, resolved to explicit values."""

    episode_index: int
    outcome: str  # success | failure
    frames: tuple[int, ...]
    values: tuple[float, ...]
    failure_onset: int = -1
    source: str | None = None  # demo | rollout, when the file says


@dataclass(frozen=True)
class Keyframes:
    subtasks: int
    episodes: dict[int, EpisodeKeyframes]


# ---- kernel ---------------------------------------------------------------------------------------
def progress_target(length: int, frames, values, outcome: str = "success", failure_onset: int = -1) -> np.ndarray:
    """The signed progress target of one episode, float32 (length,)."""
    t = np.arange(length, dtype=np.float64)
    xs = np.concatenate([[0.0], np.asarray(frames, dtype=np.float64)])
    ys = np.concatenate([[0.0], np.asarray(values, dtype=np.float64)])
    p = np.interp(t, xs, ys)  # held constant after the last keyframe
    if outcome == "failure" and failure_onset >= 0:
        p[failure_onset:] *= -1.0
    return p.astype(np.float32)


# ---- parsing and validation ---------------------------------------------------------------------
def _resolve(entry: dict, subtasks: int, where: str) -> EpisodeKeyframes:
    ep = int(entry["episode_index"])
    frames, values = [], []
    for j, k in enumerate(entry["keyframes"], start=1):
        if isinstance(k, list | tuple):
            frames.append(int(k[0]))
            values.append(float(k[1]))
        else:
            frames.append(int(k))
            values.append(j / subtasks)
    onset = int(entry.get("failure_onset", -1) if entry.get("failure_onset") is not None else -1)
    return EpisodeKeyframes(ep, entry["outcome"], tuple(frames), tuple(values), onset, entry.get("source"))


def parse_keyframes(obj: dict, where: str = "keyframes") -> Keyframes:
    """A keyframe document (already loaded JSON) → Keyframes; schema-checked."""
    from tacodata.schemas import validate

    validate(obj, "keyframes", where)
    subtasks = int(obj["subtasks"])
    episodes: dict[int, EpisodeKeyframes] = {}
    for entry in obj["episodes"]:
        ek = _resolve(entry, subtasks, where)
        if ek.episode_index in episodes:
            raise TacoError(f"{where}: episode {ek.episode_index} appears twice")
        episodes[ek.episode_index] = ek
    return Keyframes(subtasks, episodes)


def read_json(path: Path):
    """A JSON file a user gives, or one TacoError saying why it cannot be read."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise TacoError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise TacoError(f"{path}: is a directory, not a JSON file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TacoError(f"{path}: not valid JSON ({exc})") from None


def load_keyframes(path: Path) -> Keyframes:
    return parse_keyframes(read_json(path), str(path))


def check_episode(ek: EpisodeKeyframes, length: int, subtasks: int, where: str) -> None:
    """Every rule of CONTRACT §4; the error names the episode and the rule."""
    ep = f"{where}: episode {ek.episode_index}"
    if ek.outcome not in ("success", "failure"):
        raise TacoError(f"{ep}: outcome must be success or failure to annotate, got {ek.outcome!r}")
    if not ek.frames:
        raise TacoError(f"{ep}: needs at least one keyframe")
    if len(ek.frames) > subtasks:
        raise TacoError(f"{ep}: {len(ek.frames)} keyframes for {subtasks} subtasks")
    f = np.asarray(ek.frames)
    if f[0] <= 0:
        raise TacoError(f"{ep}: keyframe {int(f[0])} must come after frame 0 (progress starts at (0, 0))")
    if (np.diff(f) <= 0).any():
        i = int(np.argmax(np.diff(f) <= 0))
        raise TacoError(f"{ep}: keyframes must be strictly increasing ({int(f[i])} then {int(f[i + 1])})")
    if f[-1] > length - 1:
        raise TacoError(f"{ep}: keyframe {int(f[-1])} is outside the episode (frames 0..{length - 1})")
    v = np.asarray(ek.values)
    if ((v < 0) | (v > 1)).any() or not np.isfinite(v).all():
        raise TacoError(f"{ep}: keyframe values must lie in [0, 1]")
    if (np.diff(v) < 0).any():
        raise TacoError(f"{ep}: keyframe values must not decrease")
    if ek.outcome == "success":
        if not np.isclose(v[-1], 1.0):
            raise TacoError(f"{ep}: a success must reach progress 1 (last keyframe value is {v[-1]:g}; "
                            f"{len(ek.frames)} of {subtasks} subtasks)")
        if ek.failure_onset >= 0:
            raise TacoError(f"{ep}: a success cannot have a failure_onset ({ek.failure_onset})")
    else:
        if ek.failure_onset < 0:
            raise TacoError(f"{ep}: a failure needs a failure_onset")
        if ek.failure_onset > length - 1:
            raise TacoError(f"{ep}: failure_onset {ek.failure_onset} is outside the episode (frames 0..{length - 1})")


def from_sidecar(ds, subtasks: int | None = None) -> Keyframes:
    """Keyframes, outcomes and onsets stored in the episodes sidecar (the simulator writes them).

    Without explicit values and without ``subtasks``, the subtask count is inferred as the number
    of keyframes of the successful episodes (a success reaches 1, so it has one per subtask).
    """
    from tacodata.errors import MissingSidecar

    where = str(ds.sidecar_path("episodes"))
    if ds.sidecar("episodes") is None:
        raise MissingSidecar(f"{ds.root}: no episodes sidecar with keyframes; pass --keyframes FILE")
    rows = ds.require_sidecar("annotate").to_pylist()
    if subtasks is None:
        counts = {len(r["keyframes"] or []) for r in rows if r["outcome"] == "success" and r["source"] != "imagined"}
        if len(counts) > 1:
            raise TacoError(f"{where}: successful episodes have {sorted(counts)} keyframes; pass --subtasks")
        if not counts:
            raise TacoError(f"{where}: no successful episode to infer the subtask count from; pass --subtasks")
        subtasks = counts.pop()
    episodes = {}
    for r in rows:
        if r["source"] == "imagined":
            continue
        vals = r.get("keyframe_values")
        kf = [[k, v] for k, v in zip(r["keyframes"], vals, strict=True)] if vals else list(r["keyframes"] or [])
        entry = {"episode_index": r["episode_index"], "outcome": r["outcome"], "keyframes": kf,
                 "failure_onset": r["failure_onset"]}
        episodes[r["episode_index"]] = _resolve(entry, subtasks, where)
    return Keyframes(subtasks, episodes)


def annotated_sources(src, keyframes: Keyframes | None = None) -> list[str]:
    """Each episode's ``source`` as annotate writes it: the keyframes file's where an entry gives
    one, else the episodes sidecar's (``run --check`` reads it before anything is annotated)."""
    given = keyframes.episodes if keyframes is not None else {}
    return [given[e].source if e in given and given[e].source else s
            for e, s in enumerate(src.episodes_sidecar["source"].to_pylist())]


# ---- stage ----------------------------------------------------------------------------------------
def annotate(src, keyframes: Keyframes | None = None, *, out: Path, subtasks: int | None = None,
             where: str = "keyframes", progress=None):
    """A new version with the ``progress`` column and the episodes sidecar (outcome, failure
    onset, keyframes and their values) updated. Annotate runs on demos and rollouts: an
    imagined episode in the input is an error, and so is an episode without annotation.
    """

    if keyframes is None:
        keyframes = from_sidecar(src, subtasks)
        where = str(src.sidecar_path("episodes"))
    elif src.sidecar("episodes") is not None:
        src.require_sidecar("annotate")  # a stale sidecar would mislabel sources
    side = src.episodes_sidecar.to_pylist()
    imagined = [r["episode_index"] for r in side if r["source"] == "imagined"]
    if imagined:
        raise TacoError(f"{src.root}: episode {imagined[0]} is imagined; annotate runs on demos and rollouts")
    extra = sorted(set(keyframes.episodes) - set(range(src.num_episodes)))
    if extra:
        raise TacoError(f"{where}: episode {extra[0]} is not in {src.root} ({src.num_episodes} episodes)")
    missing = [e for e in range(src.num_episodes) if e not in keyframes.episodes]
    if missing:
        raise TacoError(f"{where}: episode {missing[0]} has no annotation (every episode needs one)")
    sources = annotated_sources(src, keyframes)
    target = np.empty(src.num_frames, dtype=np.float32)
    iterator = range(src.num_episodes) if progress is None else progress(range(src.num_episodes))
    for e in iterator:
        ek = keyframes.episodes[e]
        length = int(src.lengths[e])
        check_episode(ek, length, keyframes.subtasks, where)
        target[src.episode_slice(e)] = progress_target(length, ek.frames, ek.values, ek.outcome, ek.failure_onset)
        side[e].update(outcome=ek.outcome, failure_onset=ek.failure_onset if ek.outcome == "failure" else -1,
                       keyframes=list(ek.frames), keyframe_values=list(ek.values), source=sources[e])
    stats = Stats({"episodes": src.num_episodes, **_outcome_counts(side), "frames": src.num_frames})
    return td.with_columns(src, {"progress": target}, out, stage="annotate",
                           params={"subtasks": keyframes.subtasks, "source": where},
                           sidecars={"episodes": rows_to_table(side)}, stage_stats=stats)


def _outcome_counts(side: list[dict]) -> dict[str, int]:
    return {"successes": sum(r["outcome"] == "success" for r in side),
            "failures": sum(r["outcome"] == "failure" for r in side)}


# ---- outcome-only rollouts ------------------------------------------------------------------------
def load_outcomes(path: Path) -> dict[int, str]:
    """An outcomes file (schemas/outcomes.schema.json) → {episode_index: success | failure}."""
    from tacodata.schemas import validate

    obj = read_json(path)
    validate(obj, "outcomes", str(path))
    out: dict[int, str] = {}
    for entry in obj["episodes"]:
        e = int(entry["episode_index"])
        if e in out:
            raise TacoError(f"{path}: episode {e} appears twice")
        out[e] = entry["outcome"]
    return out


def outcomes(src, doc: dict[int, str], *, out: Path, where: str = "outcomes"):
    """A new version whose episodes sidecar marks every episode a rollout with the given outcome,
    and nothing else: no keyframes, no onset (what a policy's rollouts carry, Algorithm 1)."""

    extra = sorted(set(doc) - set(range(src.num_episodes)))
    if extra:
        raise TacoError(f"{where}: episode {extra[0]} is not in {src.root} ({src.num_episodes} episodes)")
    missing = [e for e in range(src.num_episodes) if e not in doc]
    if missing:
        raise TacoError(f"{where}: episode {missing[0]} has no outcome (every episode needs one)")
    if src.sidecar("episodes") is not None:
        src.require_sidecar("outcomes")
    side = src.episodes_sidecar.to_pylist()
    imagined = [r["episode_index"] for r in side if r["source"] == "imagined"]
    if imagined:
        raise TacoError(f"{src.root}: episode {imagined[0]} is imagined; outcomes are for policy rollouts")
    for r in side:
        r.update(source="rollout", outcome=doc[r["episode_index"]], failure_onset=-1, keyframes=[])
        r.pop("keyframe_values", None)  # nothing of an annotation stays in an outcome-only row
    return td.with_columns(src, {}, out, stage="outcomes", params={"source": str(where)},
                           sidecars={"episodes": rows_to_table(side)},
                           stage_stats=Stats({"rollouts": len(side), **_outcome_counts(side)}))

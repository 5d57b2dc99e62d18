"""Deploying an arbitrary policy in the simulator: record its rollouts as a dataset (outcome only,
as a real team's rollouts are) or evaluate it on held-out seeds.

    class Replay:                       # any object with reset() and act(obs)
        def reset(self): ...
        def act(self, obs): return np.zeros(7, np.float32)

    ds = record("wipe_whiteboard", Replay(), "out/rollouts", rollouts=20, seed=0)
    res = evaluate("wipe_whiteboard", Replay(), episodes=200, seed=0)

**Seeds.** Every simulated scene is drawn from one integer, its scene seed. Training data
(``generate``, ``tacodata sim``, :func:`record`) derives episode i's scene seed from
``SeedSequence([seed, i])``: 32 random bits, so always below 2**32. :func:`evaluate` uses
``EVAL_SEED_BASE + `` that same 32-bit draw, i.e. scene seeds in [2**32, 2**33), a range that
training data never uses whatever its ``seed``, so no evaluation scene is ever a training scene.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from tacodata.errors import TacoError

EVAL_SEED_BASE: int = 2**32


@runtime_checkable
class SimPolicy(Protocol):
    """What the simulator deploys. ``obs`` keys: ``observation.images.front`` (H, W, 3) uint8 (the
    rendered frame), ``observation.state`` float32 (8,) as in the dataset, ``observation.tactile``
    float32 (12,), ``task`` (the instruction), ``frame_index`` and ``episode_length``. ``act``
    returns the action as float32 (7,), in the dataset's ``action`` space (CONTRACT §2)."""

    def reset(self) -> None: ...

    def act(self, obs: dict) -> np.ndarray: ...


def eval_seeds(seed: int, n: int) -> list[int]:
    """The scene seeds of :func:`evaluate`'s episodes: disjoint from every training seed."""
    from tacodata.sim.record import episode_seeds

    return [EVAL_SEED_BASE + s for s, _ in episode_seeds(seed, n)]


def _check(task: str, policy, n: int, what: str, size: int, length: int | None) -> None:
    from tacodata.sim.record import check_args

    check_args(task, size, length)
    if not (callable(getattr(policy, "reset", None)) and callable(getattr(policy, "act", None))):
        raise TacoError(f"sim: the policy ({type(policy).__name__}) needs reset() and act(obs) methods")
    if n < 1:
        raise TacoError(f"sim: need at least one {what}, got {n}")


def _act(policy):
    """``policy.act`` with its action checked: 7 finite numbers."""
    name = type(policy).__name__

    def act(obs: dict) -> np.ndarray:
        a = np.asarray(policy.act(obs), dtype=np.float32)
        if a.shape != (7,) or not np.isfinite(a).all():
            raise TacoError(f"sim: policy {name} returned an action of shape {a.shape} (finite: "
                            f"{bool(np.isfinite(a).all())}) at frame {obs['frame_index']}; an action is 7 finite "
                            "numbers (dx dy dz drx dry drz gripper)")
        return a

    return act


def _episodes(task: str, policy, scene_seeds: list[int], size: int, length: int | None, progress: bool,
              label: str):
    """(columns, sidecar, metrics) per scene seed, one environment reused, in this process (a
    policy object need not be picklable)."""
    from tacodata.sim.env import SimEnv
    from tacodata.sim.episodes import record_episode
    from tacodata.sim.record import progress_bar

    act = _act(policy)
    with SimEnv(task, size=size, render=True) as env, progress_bar(progress, label, len(scene_seeds)) as advance:
        for s in scene_seeds:
            env.reset(s, length)
            policy.reset()
            yield record_episode(env, act, source="rollout")
            advance()


def record(task: str, policy: SimPolicy, out, *, rollouts: int, seed: int = 0, size: int = 96,
           length: int | None = None, progress: bool = False):
    """``rollouts`` episodes of ``policy`` on training scenes (those of ``generate(seed=seed)``),
    written as a new outcome-only dataset at ``out`` (``source`` rollout, the outcome, no
    keyframes or onset; the ground truth in the evaluation-only ``eval_*`` fields)."""
    from tacodata.sim.env import FPS
    from tacodata.sim.episodes import outcome_only_row
    from tacodata.sim.record import check_target, episode_seeds, write_dataset

    _check(task, policy, rollouts, "rollout", size, length)
    if not 0 <= seed < 2**32:
        raise TacoError(f"sim: --seed must be in 0..2**32-1 (training seeds), got {seed}")
    out = check_target(Path(out))
    seeds = [s for s, _ in episode_seeds(seed, rollouts)]
    results = [(cols, outcome_only_row(task, side, mets))
               for cols, side, mets in _episodes(task, policy, seeds, size, length, progress, f"deploying on {task}")]
    params = {"task": task, "demos": 0, "rollouts": rollouts, "seed": seed, "size": size, "length": length,
              "fps": FPS, "outcome_only": True, "policy": _policy_name(policy)}
    return write_dataset(task, out, results, params=params, size=size, length=length, seed=seed, stage="sim",
                         extra={"policy": _policy_name(policy)})


def _policy_name(policy) -> str:
    return str(getattr(policy, "name", None) or getattr(policy, "path", None) or type(policy).__name__)


def wilson(successes: int, n: int, z: float = 1.959963984540054) -> list[float]:
    """Wilson score interval of a binomial proportion (95 % by default)."""
    if n <= 0:
        raise TacoError("wilson interval: no episodes")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [max(0.0, centre - half), min(1.0, centre + half)]


def evaluate(task: str, policy: SimPolicy, *, episodes: int, seed: int, size: int = 96,
             length: int | None = None, progress: bool = False) -> dict:
    """Success rate (with its Wilson 95 % interval), mean task score and completion steps of
    ``policy`` on ``episodes`` held-out scenes (:func:`eval_seeds`, never a training scene)."""
    from tacodata.sim.episodes import task_score

    _check(task, policy, episodes, "episode", size, length)
    if not 0 <= seed < 2**32:
        raise TacoError(f"sim: the evaluation seed must be in 0..2**32-1, got {seed}")
    seeds = eval_seeds(seed, episodes)
    per = []
    for s, (_, side, mets) in zip(seeds, _episodes(task, policy, seeds, size, length, progress,
                                                   f"evaluating on {task}"), strict=True):
        ok = side["outcome"] == "success"
        per.append({"seed": s, "outcome": side["outcome"], "task_score": task_score(task, mets),
                    "completion_step": int(side["keyframes"][-1]) if ok else None,
                    "failure_onset": int(side["failure_onset"]), "length": len(mets)})
    wins = sum(r["outcome"] == "success" for r in per)
    steps = [r["completion_step"] for r in per if r["completion_step"] is not None]
    return {"task": task, "episodes": episodes, "seed": seed, "policy": _policy_name(policy),
            "success_rate": wins / episodes, "wilson95": wilson(wins, episodes),
            "task_score": float(np.mean([r["task_score"] for r in per])),
            "completion_steps": float(np.mean(steps)) if steps else None,
            "per_episode": per, "seeds": seeds,
            "seed_scheme": f"scene seed = {EVAL_SEED_BASE} + SeedSequence([seed, i]) draw (32 bits); training "
                           f"scene seeds are below {EVAL_SEED_BASE}"}

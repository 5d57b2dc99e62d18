"""Many simulated episodes in parallel processes, written as one tacodata dataset."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow as pa

import tacodata.dataset as td
from tacodata.dataset.sidecar import rows_to_table, validate_episodes
from tacodata.errors import TacoError
from tacodata.sim.env import FPS, WORKSPACE

ROBOT_JSON = {"robot": "fr3", "action_space": "delta_ee", "rotation": "euler_xyz", "frame": "base",
              "tcp": "between the fingertip pads, z along the approach direction",
              "gripper": "command in [0, 1], 1 = closed; observation.state[7] is the opening in m (both fingers)",
              "tactile_frame": "per pad: x towards the fingertip, z the pad normal into the grasp",
              "fps": 10, "simulator": "mujoco",
              "workspace": {"min": WORKSPACE[0].tolist(), "max": WORKSPACE[1].tolist(), "frame": "base", "of": "tcp"}}


# the evaluation-only ground truth of outcome-only rollouts (docs/sim.md, "Outcome-only rollouts")
EVAL_TYPES = {"eval_keyframes": pa.list_(pa.int64()), "eval_keyframe_values": pa.list_(pa.float64()),
              "eval_failure_onset": pa.int64(), "eval_task_score": pa.float64()}


def episode_seeds(seed: int, n: int) -> list[tuple[int, int]]:
    """(scene seed, policy seed) of episode i, independent of how many episodes there are."""
    out = []
    for i in range(n):
        a, b = np.random.SeedSequence([int(seed), i]).generate_state(2)
        out.append((int(a), int(b)))
    return out


def _job(args: tuple) -> tuple[int, dict, dict]:
    from tacodata.sim.episodes import run_episode

    i, task, source, scene_seed, policy_seed, size, length, keyframes, outcome_only = args
    cols, side = run_episode(task, scene_seed, source=source, size=size, length=length, policy_seed=policy_seed,
                             keyframes=keyframes, outcome_only=outcome_only and source == "rollout")
    return i, cols, side


def features(task: str, size: int) -> dict:
    """Dataset features: CONTRACT §2 plus ``observation.sim_state`` (MuJoCo integration state)."""
    import mujoco

    from tacodata import synthetic
    from tacodata.sim.env import SimEnv

    env = SimEnv(task, size=size, render=False)
    n = mujoco.mj_stateSize(env.model, mujoco.mjtState.mjSTATE_INTEGRATION)
    feats = synthetic.features(size)
    feats["observation.state"]["names"] = [f"fr3_joint{i}" for i in range(1, 8)] + ["gripper_opening"]
    feats["action"]["names"] = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
    feats["observation.sim_state"] = {"dtype": "float64", "shape": [n], "names": None}
    return feats


def check_args(task: str, size: int, length: int | None) -> None:
    from tacodata.sim.env import TASKS

    if task not in TASKS:
        raise TacoError(f"sim: unknown task {task!r} (known: {', '.join(TASKS)})")
    if not 32 <= size <= 640:
        raise TacoError(f"sim: --size must be between 32 and 640 px (AV1 needs at least 32), got {size}")
    if length is not None and not 20 <= length <= 1000:
        raise TacoError(f"sim: --length must be between 20 and 1000 frames, got {length}")


def generate(task: str, out: Path | str, *, demos: int, rollouts: int, seed: int = 0, size: int = 96,
             length: int | None = None, workers: int = 2, progress: bool = True, keyframes: str = "progress",
             outcome_only: bool = False):
    """Simulate ``demos`` expert episodes and ``rollouts`` base-policy episodes of ``task`` and
    write them (demos first) as a new dataset at ``out``. Returns the opened Dataset.

    The same arguments give the same episodes whatever ``workers`` is. ``keyframes="subtasks"``
    writes the sidecar as versions before explicit keyframe values did (completion frames only).
    ``outcome_only`` writes the rollouts as a policy's rollouts are: outcome only, with the
    simulator's ground truth in the evaluation-only ``eval_*`` fields (docs/sim.md); it takes no
    demos. Seeds are training seeds: 0 <= seed < 2**32, never the evaluation range of
    :data:`tacodata.sim.deploy.EVAL_SEED_BASE`.
    """
    from tacodata.sim.episodes import KEYFRAME_MODES

    check_args(task, size, length)
    if demos < 0 or rollouts < 0 or demos + rollouts == 0:
        raise TacoError(f"sim: need at least one episode (demos={demos}, rollouts={rollouts})")
    if outcome_only and demos:
        raise TacoError(f"sim: --outcome-only records policy rollouts only; got --demos {demos} (demos are "
                        "annotated: record them without --outcome-only)")
    if not 0 <= seed < 2**32:
        raise TacoError(f"sim: --seed must be in 0..2**32-1 (training seeds), got {seed}")
    if keyframes not in KEYFRAME_MODES:
        raise TacoError(f"sim: --keyframes must be one of {', '.join(KEYFRAME_MODES)}, got {keyframes!r}")
    out = check_target(Path(out))
    n = demos + rollouts
    jobs = [(i, task, "demo" if i < demos else "rollout", s, p, size, length, keyframes, outcome_only)
            for i, (s, p) in enumerate(episode_seeds(seed, n))]
    results: dict[int, tuple[dict, dict]] = {}
    for i, cols, side in _run(jobs, workers, progress, f"simulating {task}"):
        results[i] = (cols, side)
    params = {"task": task, "demos": demos, "rollouts": rollouts, "seed": seed, "size": size,
              "length": length, "fps": FPS}
    if keyframes != "subtasks":          # omitted in the old mode, so it writes the old datasets exactly
        params["keyframes"] = keyframes
    if outcome_only:
        params["outcome_only"] = True
    return write_dataset(task, out, [results[i] for i in range(n)], params=params, size=size, length=length,
                         seed=seed)


def check_target(out: Path) -> Path:
    return td.check_target(out)


def write_dataset(task: str, out: Path, results: list[tuple[dict, dict]], *, params: dict, size: int,
                  length: int | None, seed: int, stage: str = "sim", extra: dict | None = None):
    """Write recorded episodes (columns, sidecar row) as a new dataset with the simulator's
    sidecars (robot.json, sim.json)."""
    import mujoco

    from tacodata.sim.env import TASKS

    episodes = [td.Episode(cols, TASKS[task], side) for cols, side in results]
    feats = features(task, size)
    sim_json = {"task": task, "instruction": TASKS[task], "state": "mjSTATE_INTEGRATION",
                "state_size": feats["observation.sim_state"]["shape"][0], "mujoco": mujoco.__version__,
                "size": size, "length": length, "seed": seed, "fps": FPS, **(extra or {})}
    sidecars = {"robot.json": ROBOT_JSON, "sim.json": sim_json}
    rows = [{**side, "episode_index": i} for i, (_, side) in enumerate(results)]
    if any("eval_task_score" in r for r in rows):   # typed explicitly: an all-empty list column stays list<int64>
        table = rows_to_table(rows)
        for name, typ in EVAL_TYPES.items():
            if name in table.column_names:
                table = table.set_column(table.column_names.index(name), name,
                                         pa.array([r.get(name) for r in rows], typ))
        sidecars["episodes"] = validate_episodes(table, len(rows), "episodes sidecar")
    return td.append_episodes(None, episodes, out, stage=stage, params=params, fps=FPS, features=feats,
                              robot_type="fr3", sidecars=sidecars)


@contextmanager
def progress_bar(progress: bool, label: str, total: int):
    """A rich progress bar of episodes on stderr (silent when ``progress`` is False); yields the
    function that advances it by one."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("episodes"), TimeElapsedColumn(), console=Console(stderr=True),
                   disable=not progress)
    with bar:
        tid = bar.add_task(label, total=total)
        yield lambda: bar.advance(tid)


def _run(jobs: list, workers: int, progress: bool, label: str):
    """Run jobs in ``workers`` spawned processes (one in-process when 1), with a progress bar
    on stderr."""
    with progress_bar(progress, label, len(jobs)) as advance:
        if workers <= 1 or len(jobs) == 1:
            for job in jobs:
                yield _job(job)
                advance()
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_job, job) for job in jobs]
            for fut in as_completed(futures):
                yield fut.result()
                advance()

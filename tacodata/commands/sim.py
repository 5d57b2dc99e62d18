"""``tacodata sim``: record demonstrations and base-policy rollouts in the MuJoCo FR3 simulator."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def sim(
    task: Annotated[str, typer.Argument(help="wipe_whiteboard, insert, or a variant: wipe_whiteboard_spring, "
                                             "wipe_whiteboard_servo, wipe_whiteboard_narrow, wipe_whiteboard_press, "
                                             "wipe_whiteboard_touch, wipe_whiteboard_height, insert_touch, "
                                             "insert_press, insert_grip, insert_grip_hold "
                                             "(docs/sim.md).",
                                    show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="New dataset directory (must not exist).",
                                      show_default=False)],
    demos: Annotated[int | None, typer.Option(help="Scripted-expert demonstrations (default 4; 0 with "
                                              "--outcome-only or --policy).", show_default=False)] = None,
    rollouts: Annotated[int, typer.Option(help="Perturbed base-policy rollouts (roughly half fail).")] = 8,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same episodes.")] = 0,
    size: Annotated[int | None, typer.Option(help="Front camera image size in pixels (square; default 96, with "
                                             "--policy the policy's training images').", show_default=False)] = None,
    length: Annotated[int | None, typer.Option(help="Frames per episode at 10 fps (default: the task's "
                                               "schedule, 45 frames; insert_grip_hold 60).",
                                               show_default=False)] = None,
    workers: Annotated[int, typer.Option(help="Parallel processes.")] = 2,
    keyframes: Annotated[str, typer.Option(help="'progress': a failure's keyframes carry the true partial progress "
                                           "it reached at its onset; 'subtasks': completion frames only (how "
                                           "earlier datasets were written).")] = "progress",
    outcome_only: Annotated[bool, typer.Option("--outcome-only", help="Record the rollouts as a policy's are: "
                                               "outcome only (no keyframes, no onset); the simulator's ground "
                                               "truth goes to evaluation-only eval_* fields.")] = False,
    policy: Annotated[Path | None, typer.Option("--policy", help="Deploy this trained policy directory "
                                                "(tacodata policy train) instead of the base policy: its "
                                                "--rollouts are recorded outcome-only.", show_default=False)] = None,
    preview: Annotated[Path | None, typer.Option(help="Also write one contact-sheet PNG per episode (frames and "
                                                 "force traces) into this new directory.",
                                                 show_default=False)] = None,
) -> None:
    """Simulate an FR3 with fingertip force-torque sensors and write a LeRobot v3.0 dataset.

    Demos come from a scripted expert, rollouts from a perturbed base policy or --policy DIR.

    Records video, 12-D tactile, joints, delta end-effector actions and the MuJoCo state per frame.

    Outcome, keyframes and failure onset come from the simulator (the episodes sidecar).

    With --outcome-only the rollouts carry their outcome only, as a real policy's do.

    Example: [bold]tacodata sim wipe_whiteboard -o data/wipe --demos 4 --rollouts 8 --seed 0[/bold]

    Example: [bold]tacodata sim wipe_whiteboard --policy runs/pi1 --rollouts 20 -o data/pi1-rollouts[/bold]
    """
    from collections import Counter

    from rich.console import Console

    from tacodata.errors import TacoError
    from tacodata.sim import generate

    if preview is not None and preview.exists():
        raise TacoError(f"{preview}: already exists; --preview needs a new directory")
    if policy is not None:
        if demos:
            raise TacoError(f"--policy records the policy's rollouts only; got --demos {demos}")
        ds = deploy(task, policy, out, rollouts=rollouts, seed=seed, size=size, length=length)
    else:
        if demos is None:
            demos = 0 if outcome_only else 4
        ds = generate(task, out, demos=demos, rollouts=rollouts, seed=seed, size=96 if size is None else size,
                      length=length, workers=workers, keyframes=keyframes, outcome_only=outcome_only)
    if preview is not None:
        write_previews(ds, task, preview)
    side = ds.episodes_sidecar
    counts = Counter(zip(side["source"].to_pylist(), side["outcome"].to_pylist(), strict=True))
    parts = [f"{src} {outcome} {n}" for (src, outcome), n in sorted(counts.items())]
    Console().print(f"[bold]{ds.root}[/bold]: {ds.num_episodes} episodes, {ds.num_frames} frames at "
                    f"{ds.fps} fps ({', '.join(parts)})")


def deploy(task: str, policy_dir: Path, out: Path, **kw):
    """Load a trained policy with ``tacodata.policy.load_sim_policy`` and record its rollouts."""
    from tacodata.errors import TacoError
    from tacodata.sim.deploy import record
    from tacodata.sim.record import check_args, check_target

    check_args(task, 96 if kw["size"] is None else kw["size"], kw["length"])
    check_target(out)
    if not policy_dir.is_dir():
        raise TacoError(f"--policy {policy_dir}: not a directory (a trained policy, from `tacodata policy train`)")
    try:
        from tacodata.policy import load_sim_policy
    except (ImportError, AttributeError) as exc:
        raise TacoError(f"--policy: the policy module is not available ({exc})") from None
    policy = load_sim_policy(policy_dir)
    kw["size"] = policy.deploy_size(kw["size"])
    check_args(task, kw["size"], kw["length"])
    return record(task, policy, out, progress=True, **kw)


def write_previews(ds, task: str, folder: Path) -> None:
    """One contact sheet per episode, from the written dataset (decoded video, stored tactile)."""
    from tacodata.sim.preview import contact_sheet

    folder.mkdir(parents=True)
    rows = ds.episodes_sidecar.to_pylist()
    for ep in range(ds.num_episodes):
        tactile = ds.episode_columns(ep, ["observation.tactile"])["observation.tactile"]
        name = f"episode_{ep:03d}_{rows[ep]['source']}_{rows[ep]['outcome']}.png"
        contact_sheet(ds.frames(ep), tactile, rows[ep], task, folder / name)


def register(app: typer.Typer) -> None:
    app.command()(sim)

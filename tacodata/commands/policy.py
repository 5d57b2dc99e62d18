"""``tacodata policy train|eval``: the CFG-RL policy (paper §3.3) trained on tacodata's output and
evaluated in the embedded simulator."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import print_table

policy_app = typer.Typer(help="The CFG-RL policy ('taco', a lerobot policy): train it on a dataset, evaluate it "
                         "in the simulator.", no_args_is_help=True, rich_markup_mode="rich")


@policy_app.command()
def train(
    dataset: Annotated[Path, typer.Argument(help="A LeRobot dataset with the 'advantage' column (tacodata label), "
                                            "or any with --no-advantage.", show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Policy directory to write (must not exist).",
                                      show_default=False)],
    steps: Annotated[int, typer.Option(help="Optimizer steps.")] = 2000,
    guidance: Annotated[float, typer.Option(help="Guidance weight w (>= 1) stored for inference.")] = 1.5,
    no_advantage: Annotated[bool, typer.Option("--no-advantage", help="Plain behaviour cloning: no label, no "
                                               "guidance.")] = False,
    no_tactile: Annotated[bool, typer.Option("--no-tactile", help="No tactile conditioning (c_f left out).")]
    = False,
    init: Annotated[Path | None, typer.Option(help="Warm start from this policy directory; its image trunk is "
                                              "frozen (knowledge insulation).", show_default=False)] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Samples per step.")] = 64,
    chunk: Annotated[int | None, typer.Option(help="Actions per predicted chunk (default 8).",
                                              show_default=False)] = None,
    flow_steps: Annotated[int | None, typer.Option("--flow-steps", help="Euler steps at inference (default 10).",
                                                   show_default=False)] = None,
    seed: Annotated[int, typer.Option(help="Seed of the initialization and the batches.")] = 0,
    lr: Annotated[float | None, typer.Option(help="Learning rate (default 1e-3, or 1e-4 with --init).",
                                             show_default=False)] = None,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads (1 is faster on a busy machine).")] = None,
    contact_steps: Annotated[int | None, typer.Option(
        "--contact-steps", help="Stored for inference: while the fingertips press (above 3 N), re-plan the "
        "chunk after at most this many actions (1 to 4; default: every 4 everywhere).", show_default=False)] = None,
) -> None:
    """Train the [bold]taco[/bold] policy; the directory loads with lerobot's from_pretrained.

    Example: [bold]tacodata policy train runs/wipe/iter-1/train -o runs/wipe/pi1 --steps 2000[/bold]
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from tacodata.errors import TacoError
    from tacodata.policy.training import train_policy

    if batch_size < 1:
        raise TacoError(f"--batch-size must be >= 1, got {batch_size}")
    if chunk is not None and chunk < 1:
        raise TacoError(f"--chunk must be >= 1, got {chunk}")
    if flow_steps is not None and flow_steps < 1:
        raise TacoError(f"--flow-steps must be >= 1, got {flow_steps}")
    n_action = None if chunk is None else max(1, min(4, chunk))
    if contact_steps is not None and not 1 <= contact_steps <= (n_action or 4):
        raise TacoError(f"--contact-steps must be in [1, {n_action or 4}] (the actions executed per chunk), "
                        f"got {contact_steps}")
    cols = (TextColumn("training"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
            TimeElapsedColumn())
    with Progress(*cols, console=Console(stderr=True), transient=True) as prog:
        task = prog.add_task("train", total=steps, info="loading frames")

        def on_step(step: int, total: int, loss: float) -> None:
            prog.update(task, completed=step, info=f"loss {loss:.4f}")

        path = train_policy(dataset, out, steps=steps, guidance=guidance, use_advantage=not no_advantage,
                            use_tactile=not no_tactile, init=init, seed=seed, batch_size=batch_size,
                            chunk_size=chunk, n_action_steps=n_action, flow_steps=flow_steps, lr=lr,
                            threads=threads, progress=on_step,
                            options=None if contact_steps is None else {"contact_action_steps": contact_steps})
    rec = json.loads((path / "training.json").read_text())
    rows = [("policy", str(path)), ("dataset", f"{rec['dataset']} ({rec['episodes']} episodes, {rec['frames']} "
                                               "frames)"),
            ("CFG-RL", (f"label yes, w = {rec['guidance']:g}" if rec["use_advantage"] else "label no (BC)")
             + f", tactile {'yes' if rec['use_tactile'] else 'no'}"),
            ("warm start", f"{rec['init']} (frozen: {', '.join(rec['frozen'])})" if rec["init"] else "-"),
            ("parameters (trainable)", f"{rec['parameters']} ({rec['trainable_parameters']})"),
            ("steps", f"{rec['steps']} in {rec['seconds']:.0f} s, final loss {rec['final_loss']:.4f}")]
    print_table("policy train", rows)


@policy_app.command("eval")
def evaluate(
    policy_dir: Annotated[Path, typer.Argument(metavar="DIR", help="A trained policy directory.",
                                               show_default=False)],
    task: Annotated[str, typer.Option(help="Simulator task, as in `tacodata sim` (wipe_whiteboard, insert or a "
                                           "variant; docs/sim.md).", show_default=False)],
    episodes: Annotated[int, typer.Option(help="Held-out episodes to run.")] = 30,
    seed: Annotated[int, typer.Option(help="Seed of the episodes (and of the flow's noise).")] = 1000,
    guidance: Annotated[float | None, typer.Option(help="Override the policy's guidance weight w.",
                                                   show_default=False)] = None,
    size: Annotated[int | None, typer.Option(help="Camera image size in px (default: the policy's training "
                                             "images'; another size is an error).", show_default=False)] = None,
    length: Annotated[int | None, typer.Option(help="Frames per episode (default: the task's).",
                                               show_default=False)] = None,
    out: Annotated[Path | None, typer.Option("-o", "--out", help="Also write the JSON result here (must not "
                                             "exist).", show_default=False)] = None,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads (default: one per core; 1 when other "
                                                "jobs share the machine).", show_default=False)] = None,
    contact_steps: Annotated[int | None, typer.Option(
        "--contact-steps", help="Override the policy's re-planning in contact: after at most this many actions "
        "while the fingertips press (0: off).", show_default=False)] = None,
) -> None:
    """Success rate (Wilson 95% interval), task score and completion steps in the simulator; prints JSON.

    Example: [bold]tacodata policy eval runs/wipe/pi1 --task wipe_whiteboard --episodes 30 --seed 1000[/bold]
    """
    from tacodata.errors import TacoError
    from tacodata.policy.sim_adapter import load_sim_policy

    if episodes < 1:
        raise TacoError(f"--episodes must be >= 1, got {episodes}")
    if threads is not None and threads < 1:
        raise TacoError(f"--threads must be >= 1, got {threads}")
    if out is not None and out.exists():
        raise TacoError(f"{out}: already exists")
    if out is not None and not out.parent.exists():
        raise TacoError(f"{out.parent}: parent directory does not exist")
    from tacodata.sim.deploy import evaluate as run

    if threads is not None:
        import torch

        torch.set_num_threads(threads)  # two 200-episode evaluations on two cores: 2 min 40 s each at 1, > 6 min at 2
    if contact_steps is not None and contact_steps < 0:
        raise TacoError(f"--contact-steps must be >= 0 (0: off), got {contact_steps}")
    policy = load_sim_policy(policy_dir, seed=seed, guidance=guidance, contact_steps=contact_steps)
    result = run(task, policy, episodes=episodes, seed=seed, size=policy.deploy_size(size), length=length)
    doc = {"policy": str(policy_dir), "task": task, "episodes": episodes, "seed": seed,
           "guidance": (policy.config.guidance if guidance is None else guidance) if policy.config.use_advantage
           else None, "contact_action_steps": policy.config.contact_action_steps, **_jsonable(result)}
    text = json.dumps(doc, indent=2, allow_nan=False)
    if out is not None:
        import tacodata.dataset as td

        td.atomic_write_text(out, text + "\n", overwrite=False)
    print(text)


def _jsonable(x):
    """numpy scalars/arrays and NaN (no success → no completion steps) as plain JSON values."""
    import numpy as np

    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def register(app: typer.Typer) -> None:
    app.add_typer(policy_app, name="policy")

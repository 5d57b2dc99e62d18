"""``tacodata wan train``: the Wan2.2-TI2V-5B visuo-tactile generator (the ``wan`` generator backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._sample import Cell, Episode, Frame, Seeds, Src, StripOut
from tacodata.commands._ui import print_table

wan_app = typer.Typer(help="The Wan2.2-TI2V-5B visuo-tactile generator (wan): LoRA-train a checkpoint for "
                           "[bold]--generator wan:CKPT[/bold] on a GPU host.", no_args_is_help=True,
                      rich_markup_mode="rich")


@wan_app.command()
def train(
    src: Annotated[Path, typer.Argument(help="Dataset version with demonstration episodes (source 'demo').",
                                        show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Checkpoint directory to write (must not exist).",
                                      show_default=False)],
    base: Annotated[Path, typer.Option(help="Local diffusers directory of Wan2.2-TI2V-5B (transformer/, vae/, "
                                       "text_encoder/, tokenizer/); nothing is downloaded.", show_default=False)],
    horizon: Annotated[int, typer.Option(help="Frames after the anchor: T = horizon + 1 (a multiple of 4; the "
                                         "paper: 48).")] = 48,
    height: Annotated[int, typer.Option(help="Frame height in px (a multiple of 32).")] = 480,
    width: Annotated[int, typer.Option(help="Frame width in px (a multiple of 32).")] = 640,
    steps: Annotated[int, typer.Option(help="Optimizer steps.")] = 2000,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Windows per micro-batch (per GPU).")] = 1,
    grad_accum: Annotated[int, typer.Option("--grad-accum", help="Micro-batches per optimizer step.")] = 1,
    lr: Annotated[float, typer.Option(help="Peak learning rate (warmup, cosine).")] = 1e-4,
    lora_rank: Annotated[int, typer.Option("--lora-rank", help="LoRA rank on the attention projections.")] = 32,
    lambda_f: Annotated[float, typer.Option("--lambda-f", help="Weight of the tactile flow-matching term.")] = 1.0,
    sample_steps: Annotated[int, typer.Option("--sample-steps", help="Euler steps when sampling.")] = 30,
    max_text_len: Annotated[int, typer.Option("--max-text-len", help="UMT5 tokens of the instruction.")] = 512,
    save_every: Annotated[int, typer.Option("--save-every", help="Steps between resumable states (0: none); "
                                            "a rerun of the same command resumes.")] = 100,
    no_checkpointing: Annotated[bool, typer.Option("--no-gradient-checkpointing",
                                                   help="Keep activations (faster, much more memory).")] = False,
    mixed_precision: Annotated[str | None, typer.Option("--mixed-precision", help="'bf16', 'fp16' or 'no' "
                                                        "(default: bf16 on a CUDA card with it, else no).")] = None,
    camera: Annotated[str | None, typer.Option(help="Camera feature (default: the first).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the split, batches and noise.")] = 0,
    val_fraction: Annotated[float, typer.Option("--val-fraction", help="Share of demo episodes held out.")] = 0.1,
    device: Annotated[str | None, typer.Option(help="torch device (default: cuda if available).")] = None,
) -> None:
    """Train LoRA adapters and the tactile heads on windows of T frames from the demonstrations.

    Several GPUs: [bold]accelerate launch -m tacodata.cli wan train ...[/bold]

    Example: [bold]tacodata wan train data/wipe -o ckpt/wan --base weights/Wan2.2-TI2V-5B-Diffusers[/bold]
    """
    import tacodata.dataset as td
    from tacodata.commands._ui import losses, train_progress, trained_generator_rows
    from tacodata.models.wan import WanConfig, check_base
    from tacodata.models.wan_train import TrainOptions
    from tacodata.models.wan_train import train as run

    check_base(base)
    ds = td.open(src)
    cfg = WanConfig(base=str(base.resolve()), height=height, width=width, horizon=horizon, lora_rank=lora_rank,
                    lora_alpha=float(lora_rank), lambda_f=lambda_f, sample_steps=sample_steps,
                    max_text_len=max_text_len, camera=camera)
    opts = TrainOptions(steps=steps, batch_size=batch_size, grad_accum=grad_accum, lr=lr, seed=seed,
                        val_fraction=val_fraction, save_every=save_every,
                        gradient_checkpointing=not no_checkpointing, mixed_precision=mixed_precision, device=device)
    with train_progress() as prog:
        bar = prog.add_task("wan train", total=steps, info="")

        def on_step(step: int, total: int, info: dict) -> None:
            prog.update(bar, completed=step, info=losses(info))

        path, rec, _ = run(ds, out, cfg, opts, on_step=on_step)
    rows = trained_generator_rows(path, rec, [("base", cfg.base)], [
        ("windows", f"{rec['train_windows']} of T = {horizon + 1} frames at {height}×{width}"),
        ("steps", f"{steps} on {rec['device']} ({rec['mixed_precision']}), {rec['seconds']:.0f} s"
                  + (f", resumed at {rec['resumed_from_step']}" if rec["resumed_from_step"] else ""))])
    print_table("wan train", rows)


@wan_app.command()
def sample(
    src: Src,
    model: Annotated[Path, typer.Option("--model", help="Checkpoint directory (from `tacodata wan train`).",
                                        show_default=False)],
    out: StripOut,
    episode: Episode = 0,
    frame: Frame = 0,
    seeds: Seeds = "0,1,2",
    horizon: Annotated[int, typer.Option(help="Frames after the anchor.")] = 48,
    steps: Annotated[int | None, typer.Option(help="Euler steps (default: the checkpoint's).")] = None,
    guidance: Annotated[float | None, typer.Option(help="Classifier-free guidance (default: the checkpoint's; "
                                                   "1 = off).")] = None,
    cell: Cell = 64,
) -> None:
    """Sample candidates from one anchor; a PNG strip under the real continuation (as `vtdit sample`).

    Example: [bold]tacodata wan sample data/wipe --model ckpt/wan --episode 3 --frame 10 -o strip.png[/bold]
    """
    from tacodata.backends.wan import WanGenerator
    from tacodata.commands._sample import sample_strip

    sample_strip(src, lambda: WanGenerator(str(model), steps=steps, guidance=guidance), out=out, episode=episode,
                 frame=frame, seeds=seeds, horizon=horizon, cell=cell)


def register(app: typer.Typer) -> None:
    app.add_typer(wan_app, name="wan")

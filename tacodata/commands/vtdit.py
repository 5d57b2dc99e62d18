"""``tacodata vtdit train``: the joint visuo-tactile generator (the ``vtdit`` generator backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._sample import Cell, Episode, Frame, Seeds, Src, StripOut
from tacodata.commands._ui import print_table

vtdit_app = typer.Typer(help="The joint visuo-tactile generator (vtdit): train a checkpoint for "
                             "[bold]--generator vtdit:CKPT[/bold].", no_args_is_help=True, rich_markup_mode="rich")


@vtdit_app.command()
def train(
    src: Annotated[Path, typer.Argument(help="Dataset version with demonstration episodes (source 'demo').",
                                        show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Checkpoint directory to write (must not exist).",
                                      show_default=False)],
    horizon: Annotated[int, typer.Option(help="Frames after the anchor: windows have T = horizon + 1 frames "
                                         "(a multiple of 4; the paper uses 48).")] = 8,
    steps: Annotated[int, typer.Option(help="DiT optimizer steps.")] = 400,
    ae_steps: Annotated[int, typer.Option("--ae-steps", help="Autoencoder steps (before the DiT's).")] = 300,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Windows per step.")] = 8,
    image_size: Annotated[int, typer.Option("--image-size", help="Frame side in px (frames are resized).")] = 32,
    dim: Annotated[int, typer.Option(help="DiT hidden size d (the paper: 3072).")] = 128,
    depth: Annotated[int, typer.Option(help="DiT blocks.")] = 4,
    heads: Annotated[int, typer.Option(help="Attention heads.")] = 4,
    lambda_f: Annotated[float, typer.Option("--lambda-f", help="Weight of the tactile flow-matching term.")] = 1.0,
    sample_steps: Annotated[int, typer.Option("--sample-steps", help="Euler steps when sampling.")] = 20,
    camera: Annotated[str | None, typer.Option(help="Camera feature (default: the first).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the split, the initialization, batches and noise.")] = 0,
    val_fraction: Annotated[float, typer.Option("--val-fraction", help="Share of demo episodes held out for "
                                                "the tactile NRMSE.")] = 0.2,
    lr: Annotated[float, typer.Option(help="Peak DiT learning rate (warmup, cosine).")] = 5e-4,
    device: Annotated[str | None, typer.Option(help="torch device (default: cuda if available, else cpu).")] = None,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads (default: torch's; 1 is faster on "
                                                "a busy machine).")] = None,
) -> None:
    """Train the generator on sliding windows of T frames from the demonstrations.

    Example: [bold]tacodata vtdit train demo/sim -o ckpt/vtdit --horizon 8 --steps 400[/bold]
    """
    import tacodata.dataset as td
    from tacodata.commands._ui import losses, train_progress, trained_generator_rows
    from tacodata.errors import TacoError
    from tacodata.models.vtdit import VTDiTConfig
    from tacodata.models.vtdit_train import TrainOptions
    from tacodata.models.vtdit_train import train as run

    if threads is not None and threads < 1:
        raise TacoError(f"--threads must be at least 1, got {threads}")
    ds = td.open(src)
    cfg = VTDiTConfig(image_size=image_size, horizon=horizon, dim=dim, depth=depth, heads=heads,
                      lambda_f=lambda_f, sample_steps=sample_steps, camera=camera)
    opts = TrainOptions(steps=steps, ae_steps=ae_steps, batch_size=batch_size, lr=lr, seed=seed,
                        val_fraction=val_fraction, device=device, threads=threads)
    with train_progress() as prog:
        bars = {"load": prog.add_task("decoding episodes", total=None, info="")}

        def on_step(phase: str, step: int, total: int, info: dict) -> None:
            if phase == "load":
                prog.advance(bars["load"])
                return
            if phase not in bars:
                bars[phase] = prog.add_task(phase, total=total, info="")
            prog.update(bars[phase], completed=step, info=losses(info))

        path, rec, _ = run(ds, out, cfg, opts, on_step=on_step)
    rows = trained_generator_rows(path, rec, [], [
        ("windows train / held out", f"{rec['train_windows']} / {rec['val_windows']} of T = {horizon + 1} frames"),
        ("steps", f"{ae_steps} autoencoder + {steps} DiT on {rec['device']}, {rec['seconds']:.0f} s"),
        ("autoencoder PSNR", f"{rec['ae_psnr_db']:.1f} dB")])
    print_table("vtdit train", rows)


@vtdit_app.command()
def sample(
    src: Src,
    model: Annotated[Path, typer.Option("--model", help="Checkpoint directory (from `tacodata vtdit train`).",
                                        show_default=False)],
    out: StripOut,
    episode: Episode = 0,
    frame: Frame = 0,
    seeds: Seeds = "0,1,2",
    horizon: Annotated[int, typer.Option(help="Frames after the anchor.")] = 8,
    cell: Cell = 64,
) -> None:
    """Sample candidates from one anchor and write them as a PNG strip under the real continuation.

    Each row is one segment (frame 0 is the anchor); the last column plots left and right normal
    force (fz) over the segment, real in grey, the row's own in colour.

    Example: [bold]tacodata vtdit sample demo/sim --model ckpt/vtdit --episode 3 --frame 10 -o strip.png[/bold]
    """
    from tacodata.backends.vtdit import VTDiTGenerator
    from tacodata.commands._sample import sample_strip

    sample_strip(src, lambda: VTDiTGenerator(str(model)), out=out, episode=episode, frame=frame,
                 seeds=seeds, horizon=horizon, cell=cell)


def register(app: typer.Typer) -> None:
    app.add_typer(vtdit_app, name="vtdit")

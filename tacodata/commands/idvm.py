"""``tacodata idvm train|eval``: the inverse dynamics and value model."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from tacodata.commands._ui import bar, print_table

idvm_app = typer.Typer(help="The inverse dynamics and value model (IDVM): train a checkpoint, evaluate a backend.",
                       no_args_is_help=True, rich_markup_mode="rich")

In = Annotated[Path, typer.Argument(help="Annotated dataset version (with the 'progress' column).",
                                    show_default=False)]


@idvm_app.command()
def train(
    src: In,
    out: Annotated[Path, typer.Option("-o", "--out", help="Checkpoint directory to write (must not exist).",
                                      show_default=False)],
    epochs: Annotated[int, typer.Option(help="Passes over the training frames.")] = 20,
    steps: Annotated[int | None, typer.Option(help="Optimizer steps (overrides --epochs).")] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames per step.")] = 64,
    image_size: Annotated[int, typer.Option("--image-size", help="Input size in px (frames are resized; "
                                            "a multiple of 14 for dinov2).")] = 64,
    seed: Annotated[int, typer.Option(help="Seed of the split, the initialization and the batches.")] = 0,
    backbone: Annotated[str, typer.Option(help="'cnn' (small CNN from scratch) or 'dinov2:PATH' (local "
                                          "DINOv2-with-registers weights; needs the wan or dinov2 extra).")
                       ] = "cnn",
    frames: Annotated[int, typer.Option(help="Frames the model sees: 1 (I_t, the paper's U(I_t, F_t)) or 2 "
                                        "(I_t and I_t+1: inverse dynamics that sees the motion).")] = 1,
    tune_blocks: Annotated[int, typer.Option("--tune-blocks", help="dinov2: fine-tune its last N blocks "
                                             "(0: frozen).")] = 0,
    no_tactile: Annotated[bool, typer.Option("--no-tactile", help="Vision only (the paper's Table 2 ablation).")]
    = False,
    val_fraction: Annotated[float, typer.Option("--val-fraction", help="Share of episodes held out, per outcome.")]
    = 0.2,
    lr: Annotated[float, typer.Option(help="Peak learning rate (one-cycle schedule).")] = 1e-3,
    device: Annotated[str | None, typer.Option(help="torch device (default: cuda if available, else cpu).")] = None,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads (default: torch's; 1 is faster on a "
                                                "busy machine).")] = None,
) -> None:
    """Train an IDVM checkpoint on the [bold]action[/bold] and [bold]progress[/bold] columns.

    Example: [bold]tacodata idvm train demo/annotated -o ckpt/idvm --epochs 20[/bold]
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    import tacodata.dataset as td
    from tacodata.models.train import TrainOptions
    from tacodata.models.train import train as run

    ds = td.open(src)
    opts = TrainOptions(epochs=epochs, steps=steps, batch_size=batch_size, image_size=image_size, seed=seed,
                        backbone=backbone, frames=frames, tune_blocks=tune_blocks, use_tactile=not no_tactile,
                        val_fraction=val_fraction, lr=lr, device=device, threads=threads)
    cols = (TextColumn("training"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
            TimeElapsedColumn())
    with Progress(*cols, console=Console(stderr=True), transient=True) as prog:
        task = prog.add_task("train", total=None, info="loading frames")
        last = {}

        def on_step(step: int, total: int, info: dict) -> None:
            last.update(info)
            text = f"loss {last['loss']:.4f}" + (f"  val {last['val_loss']:.4f}" if "val_loss" in last else "")
            prog.update(task, completed=step, total=total, info=text)

        path, rec = run(ds, out, opts, on_step=on_step)
    final = rec["history"][-1] if rec["history"] else {}
    rows = [("checkpoint", str(path)), ("dataset", f"{rec['dataset']} ({rec['dataset_id']})"),
            ("backbone / frames / tactile", f"{backbone} / {frames} / {'no' if no_tactile else 'yes'}"),
            ("episodes train / val", f"{len(rec['train_episodes'])} / {len(rec['val_episodes'])} "
                                     f"(val: {', '.join(map(str, rec['val_episodes'])) or '-'})"),
            ("frames train / val", f"{rec['train_frames']} / {rec['val_frames']}"),
            ("steps (epochs)", f"{rec['steps']} ({rec['epochs']:g}) on {rec['device']}, {rec['seconds']:.0f} s"),
            ("kept weights", f"step {rec['best_step']} (loss {rec['best_loss']:.4f})")]
    if "val_loss" in final:
        rows.append(("final val loss (action / progress)",
                     f"{final['val_loss']:.4f} ({final['val_action']:.4f} / {final['val_progress']:.4f})"))
    print_table("idvm train", rows)


@idvm_app.command("eval")
def evaluate(
    src: In,
    model: Annotated[str, typer.Option("--model", help="Progress backend spec, e.g. 'idvm:CKPT' or 'oracle'.")],
    split: Annotated[str, typer.Option(help="'val' (the checkpoint's held-out episodes), 'train', 'all', or "
                                       "'auto': val when IN is the dataset the checkpoint was trained on, "
                                       "else all.")] = "auto",
    window: Annotated[int, typer.Option(help="Window Δ of the onset rule (frames).")] = 5,
    eps: Annotated[float, typer.Option(help="Threshold ε of the onset rule.")] = 0.01,
    tolerance: Annotated[int, typer.Option(help="FPL: |t* − annotated onset| allowed, in frames.")] = 5,
    tail: Annotated[int, typer.Option(help="SA: trajectory score = mean progress over the last N frames.")] = 5,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Action Loss, success AUROC (SA), progress rank correlation (VOC), failure localization (FPL).

    Example: [bold]tacodata idvm eval demo/annotated --model idvm:ckpt/idvm --json[/bold]
    """
    import tacodata.dataset as td
    from tacodata.backends import ProgressModel, resolve
    from tacodata.errors import TacoError
    from tacodata.stages.evaluate import evaluate as run

    if split not in ("auto", "val", "train", "all"):
        raise TacoError(f"--split must be auto, val, train or all, got {split!r}")
    ds = td.open(src)
    backend = resolve(model, ProgressModel)
    record = (getattr(backend, "meta", None) or {}).get("training", {})
    same = bool(record) and record.get("dataset_id") == (ds.lineage or {}).get("id")
    if split == "auto":
        split = "val" if same and record.get("val_episodes") else "all"
    if split in ("val", "train"):
        if not same:
            raise TacoError(f"--split {split}: {src} is not the dataset {model} was trained on (lineage id "
                            f"{(ds.lineage or {}).get('id')} vs {record.get('dataset_id')}); use --split all")
        episodes = record[f"{split}_episodes"]
        if not episodes:
            raise TacoError(f"--split {split}: the checkpoint has no {split} episodes")
    else:
        episodes = None
    res = run(ds, backend, episodes, window=window, eps=eps, tolerance=tolerance, tail=tail,
              progress=None if as_json else bar(f"eval ({model})"))
    res["split"] = split
    if as_json:
        print(json.dumps(res, indent=2))
        return

    def f(x) -> str:
        return "-" if x is None else f"{x:.3f}"

    rows = [("dataset / split", f"{res['dataset']} / {split}"), ("model", model),
            ("episodes", f"{res['episodes']} ({res['successes']} success, {res['failures']} failure)"),
            ("Action Loss (Smooth L1, standardized)", f(res["action_loss"])),
            ("progress MSE", f(res["progress_mse"])),
            ("SA (success AUROC)", f"{f(res['sa'])}  score: {res['sa_score']}"),
            ("VOC (Spearman, successes)", f(res["voc"])),
            ("FPL", f"{f(res['fpl'])}  {res['fpl_rule']}")]
    if res.get("onset_error_mean") is not None:
        rows.append(("|t* − annotated onset|", f"mean {res['onset_error_mean']:.1f} frames"
                                                f" ({res['onset_missed']} with no t*)"))
    print_table("idvm eval", rows)


def register(app: typer.Typer) -> None:
    app.add_typer(idvm_app, name="idvm")

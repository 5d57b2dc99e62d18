"""Shared CLI helpers: progress bars and summary tables on stderr/stdout."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def bar(description: str):
    """A wrapper that shows a rich progress bar (on stderr) while iterating."""

    def wrap(items: Iterable[T], total: int | None = None) -> Iterator[T]:
        from rich.console import Console
        from rich.progress import track

        if total is None:
            items = list(items)
            total = len(items)
        yield from track(items, description=description, console=Console(stderr=True), transient=True, total=total)

    return wrap


def stdout_console():
    """The console for results: the terminal's width, or 160 columns into a file or a pipe (rich's
    80 would wrap every path in a log)."""
    import sys

    from rich.console import Console

    return Console(width=None if sys.stdout.isatty() else 160)


def print_table(title: str, rows: list[tuple[str, str]]) -> None:
    from rich.table import Table

    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    for k, v in rows:
        table.add_row(k, v)
    stdout_console().print(table)


def print_stats(stage: str, stats) -> None:
    """The stage's stats as one line on stdout (``anchor: 12 anchors, …; skipped: …``)."""
    from tacodata.stats import line

    stdout_console().print(line(stage, stats), highlight=False, soft_wrap=True)


def train_progress():
    """The progress display of a generator's training (on stderr): phase, bar, steps, losses, time."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
            TimeElapsedColumn())
    return Progress(*cols, console=Console(stderr=True), transient=True)


def losses(info: dict) -> str:
    return "  ".join(f"{k} {v:.4f}" for k, v in info.items())


def trained_generator_rows(path, rec: dict, head: list[tuple[str, str]], middle: list[tuple[str, str]]
                           ) -> list[tuple[str, str]]:
    """The summary rows of a trained generator (vtdit, wan): checkpoint, ``head``, data, ``middle``,
    the flow loss and the held-out tactile NRMSE when there were held-out windows."""
    first, last = rec["loss_first_last"]
    rows = [("checkpoint", str(path)), *head, ("dataset", f"{rec['dataset']} ({rec['dataset_id']})"),
            ("episodes train / held out", f"{len(rec['train_episodes'])} / {len(rec['val_episodes'])}"),
            *middle, ("flow loss first → last 10%", f"{first:.4f} → {last:.4f}")]
    if rec["heldout"]:
        h = rec["heldout"]
        rows.append(("held-out tactile NRMSE", f"{h['nrmse']:.3f} (F_0 held constant: {h['nrmse_hold_f0']:.3f}; "
                                               f"{h['windows']} windows)"))
    return rows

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

"""What a stage did: counts and drop reasons, one small type for every stage (CONTRACT §4).

A stage's run returns its new version, and the version carries its :class:`StageStats` as
``version.stats``: what it processed or made (``counts``) and how many items it left out, per
typed reason (``dropped``, a :class:`Skip` or the filter's ``Code``). The CLI prints
:meth:`StageStats.line` and the loop writes :meth:`StageStats.as_dict` into ``summary.json``.
The dataset layer stores the same dict in the version's ``lineage.json`` (``"stats"``), so a
version reopened later (the loop resuming) has the stats it was made with.

This module sits at the bottom, beside :mod:`tacodata.errors`: the dataset layer reads it, the
stages fill it. Any object with ``counts``, ``dropped``, ``as_dict()`` and ``text()`` fits
(:class:`Stats` here; ``FilterStats`` of the filter stage).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable


class Skip(StrEnum):
    """Why a stage left an episode (or a correction) out of what it worked on."""

    DEMO = "demos"  # anchor: demonstrations have no failure to recover from
    SUCCESSFUL = "successful"  # anchor: successful rollouts
    NO_STALL = "no stall"  # anchor: a failed rollout whose candidate set A is empty
    OVER_RATIO = "over the ratio"  # label: corrections dropped by the --ratio cap
    NOT_SELECTED = "not selected"  # select: episodes not in --episodes
    OTHER_PART = "in the other part"  # split: the episodes of the other part


@runtime_checkable
class StageStats(Protocol):
    counts: dict[str, int]
    dropped: dict  # {typed reason (a StrEnum): count}

    def as_dict(self) -> dict: ...

    def text(self) -> str: ...


@dataclass
class Stats:
    """``counts``: label → number, in reading order ("anchors": 12); ``dropped``: reason → number."""

    counts: dict[str, int] = field(default_factory=dict)
    dropped: dict[StrEnum, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        """``{"counts": {...}, "dropped": {"<reason>": n}}`` (JSON-ready; zero drops left out)."""
        return record(self)

    def text(self) -> str:
        """``"12 anchors, 9 failed episodes; skipped: 3 successful, 1 no stall"``."""
        head = ", ".join(f"{v} {k}" for k, v in self.counts.items())
        drops = ", ".join(f"{v} {k}" for k, v in self.dropped.items() if v)
        return f"{head}; skipped: {drops}" if drops else head

    @classmethod
    def from_dict(cls, doc: dict) -> Stats:
        """The inverse of :meth:`as_dict`; a reason that is not a :class:`Skip` stays its text."""
        def typed(reason: str):
            try:
                return Skip(reason)
            except ValueError:
                return reason

        return cls({k: int(v) for k, v in (doc.get("counts") or {}).items()},
                   {typed(k): int(v) for k, v in (doc.get("dropped") or {}).items()})


def record(stats: StageStats | None) -> dict | None:
    """The JSON form of any :class:`StageStats` (what lineage.json and summary.json hold)."""
    if stats is None:  # a version written before stages recorded stats
        return None
    return {"counts": {k: int(v) for k, v in stats.counts.items()},
            "dropped": {str(k): int(v) for k, v in stats.dropped.items() if v}}


def line(stage: str, stats: StageStats | None) -> str:
    """The one line the CLI prints for a stage, alike for every :class:`StageStats`:
    ``"anchor: 12 anchors, …; skipped: …"``."""
    if stats is None:
        return f"{stage}: no stats recorded"
    if not hasattr(stats, "counts"):  # an object with text() only
        return f"{stage}: {stats.text()}"
    return f"{stage}: {Stats(dict(stats.counts), dict(stats.dropped)).text()}"

"""Where per-anchor work runs: in this process (``local``) or on a Ray cluster (``ray[:ADDRESS]``).

A runner maps a worker over work items. The worker is built once per process (per Ray actor)
from a picklable factory, so heavy backends (a simulator, a model) are set up once per worker,
and each item's result is written by the worker itself (imagine's unit files), so only small
records travel back. Ray is imported only in :mod:`tacodata.runners.ray_runner`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

from tacodata.errors import TacoError


class LocalRunner:
    name = "local"

    def map(self, factory: Callable[[], Callable[[dict], dict]], items: Iterable[dict], *,
            resources: dict | None = None) -> Iterator[dict]:
        worker = factory()
        for item in items:
            yield worker(item)

    def close(self) -> None:
        pass


def get_runner(spec: str | None):
    """``local`` (default), ``ray`` (a local Ray instance) or ``ray:ADDRESS`` (an existing cluster)."""
    if spec in (None, "", "local"):
        return LocalRunner()
    if spec == "ray" or spec.startswith("ray:"):
        from tacodata.runners.ray_runner import RayRunner

        return RayRunner(spec.partition(":")[2] or None)
    raise TacoError(f"unknown runner {spec!r}: use local, ray or ray:ADDRESS")

"""Where per-item work runs: in this process (``local``) or on a Ray cluster (``ray[:ADDRESS]``).

One executor, two adapters (docs/architecture.md):

- a **worker** (:class:`Worker`) is a picklable object built from specs (a dataset path, backend
  specs, plain options). ``setup()`` is called once per worker process (here, or once per Ray
  actor) and builds what is heavy (a simulator, a model); ``worker(item)`` then handles one
  item and returns a small JSON-ready record. The same worker class serves both runners: a
  local caller may hand it objects it already built, which ``setup()`` then keeps;
- a **runner** maps a worker over items: :class:`LocalRunner` here, ``RayRunner`` (Ray Data,
  an actor pool; Ray is imported only in :mod:`tacodata.runners.ray_runner`);
- :func:`run_units` is the executor for work that leaves a file per item (imagine's anchors): it
  owns the unit files, writes each one atomically inside the worker, and skips units a previous,
  interrupted run finished, so a rerun resumes with the same result.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from tacodata.dataset import staged_file
from tacodata.errors import TacoError


@runtime_checkable
class Worker(Protocol):
    def setup(self) -> None:
        """Build the heavy parts, once per process or actor."""

    def __call__(self, item: dict) -> dict: ...


class _FactoryWorker:
    """A worker from a zero-argument factory (the older runner interface): ``setup`` calls it."""

    def __init__(self, factory: Callable[[], Callable[[dict], dict]]):
        self.factory, self.fn = factory, None

    def setup(self) -> None:
        self.fn = self.factory()

    def __call__(self, item: dict) -> dict:
        return self.fn(item)


def as_worker(obj) -> Worker:
    """``obj`` itself when it is a :class:`Worker`; a factory is adapted (its product is set up once)."""
    return obj if isinstance(obj, Worker) else _FactoryWorker(obj)


class LocalRunner:
    name = "local"

    def map(self, worker, items: Iterable[dict], *, resources: dict | None = None) -> Iterator[dict]:
        items = list(items)
        if not items:
            return
        worker = as_worker(worker)
        worker.setup()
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


# ---- the unit executor -----------------------------------------------------------------------------
def unit_key(config: dict, item: dict) -> str:
    """The name of an item's unit file: a hash of the run's configuration and the item."""
    blob = json.dumps({**config, **item}, sort_keys=True).encode()
    return hashlib.blake2b(blob, digest_size=10).hexdigest()


def save_unit(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a unit atomically: a killed process leaves no half-written unit."""
    with staged_file(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


class UnitWorker:
    """Wraps a worker whose ``__call__`` returns arrays: writes them as the item's unit file and
    returns the record ``{**item, "path", "reused"}``. A unit that exists is not recomputed."""

    def __init__(self, inner: Worker, work: str, config: dict):
        self.inner, self.work, self.config = inner, work, config

    def setup(self) -> None:
        self.inner.setup()

    def __call__(self, item: dict) -> dict:
        path = Path(self.work) / f"{unit_key(self.config, item)}.npz"
        reused = path.is_file()
        if not reused:
            save_unit(path, self.inner(item))
        return {**item, "path": str(path), "reused": reused}


def run_units(runner, worker: Worker, items: list[dict], *, work: Path, config: dict,
              resources: dict | None = None) -> Iterator[dict]:
    """Records ``{**item, "path", "reused"}`` for every item, in item order.

    ``work`` holds one unit file per item, named by :func:`unit_key` of ``config`` and the item,
    and ``config.json``. Units finished by an earlier run are reported as reused without starting
    a worker; the rest run on ``runner``, each unit written by the worker that computed it.
    """
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    (work / "config.json").write_text(json.dumps(config, indent=2))
    paths = [work / f"{unit_key(config, item)}.npz" for item in items]
    finished = [path.is_file() for path in paths]
    pending = [item for item, done in zip(items, finished, strict=True) if not done]
    results = runner.map(UnitWorker(worker, str(work), config), pending, resources=resources)
    for item, path, done in zip(items, paths, finished, strict=True):  # in item order (both runners keep it)
        yield {**item, "path": str(path), "reused": True} if done else next(results)

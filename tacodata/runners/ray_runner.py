"""The Ray runner: work items through Ray Data, ``map_batches`` with an actor pool.

Each actor sets the worker up once (the generator and the labelling model), with the resources
the backend declares (``resources = {"num_cpus": …, "num_gpus": …}``); items are mapped one per
batch, and the driver receives their small result records, in input order.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

from tacodata.errors import TacoError
from tacodata.runners import as_worker


class _Actor:
    """One Ray actor: the worker is set up once here, then maps its batches."""

    def __init__(self, worker):
        self.worker = as_worker(worker)
        self.worker.setup()

    def __call__(self, batch: dict) -> dict:
        import json

        import numpy as np

        out = [self.worker(json.loads(item)) for item in batch["item"]]
        return {"result": np.array([json.dumps(r) for r in out], dtype=object)}


class RayRunner:
    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None):
        # Workers share this environment (same machine or the same image on a cluster): no uv
        # runtime-env packaging of the working directory.
        os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
        try:
            import ray
        except ImportError:
            raise TacoError("the ray runner needs Ray: pip install 'tacodata[ray]'") from None
        self.ray = ray
        self._started = False
        if not ray.is_initialized():
            kwargs = {"address": address} if address else {"num_cpus": num_cpus or os.cpu_count() or 1}
            try:
                ray.init(include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                         configure_logging=True, **kwargs)
            except ConnectionError as exc:
                raise TacoError(f"cannot reach the Ray cluster at {address}: {exc}") from None
            self._started = True

    def map(self, worker, items: Iterable[dict], *, resources: dict | None = None) -> Iterator[dict]:
        """``worker`` (a :class:`~tacodata.runners.Worker`, pickled to each actor) over ``items``."""
        import json
        import logging

        ray = self.ray
        for name in ("ray", "ray.data"):
            logging.getLogger(name).setLevel(logging.WARNING)
        items = [json.dumps(it) for it in items]
        if not items:
            return
        res = {"num_cpus": 1, "num_gpus": 0, **(resources or {})}
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        ctx.execution_options.preserve_order = True
        ds = ray.data.from_items([{"item": it} for it in items], override_num_blocks=len(items))
        n_actors = max(1, min(len(items), int(ray.available_resources().get("CPU", 1) // max(res["num_cpus"], 1))))
        out = ds.map_batches(_Actor, fn_constructor_args=(worker,), batch_size=1, concurrency=n_actors,
                             num_cpus=res["num_cpus"], num_gpus=res["num_gpus"] or None)
        for row in out.iter_rows():
            yield json.loads(row["result"])

    def close(self) -> None:
        if self._started and self.ray.is_initialized():
            self.ray.shutdown()

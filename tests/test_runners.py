"""The executor (tacodata.runners): a worker is set up once per process, run_units owns the unit
files and resumes from the finished ones, and a worker pickles as its specs (what a Ray actor gets)."""

from __future__ import annotations

import pickle

import numpy as np

from tacodata.runners import LocalRunner, run_units, unit_key


class Counting:
    """A worker that records how often it was set up and which items it computed."""

    def __init__(self):
        self.setups, self.seen = 0, []

    def setup(self) -> None:
        self.setups += 1

    def __call__(self, item: dict) -> dict:
        self.seen.append(item["i"])
        return {"x": np.full(3, item["i"], dtype=np.int64)}


def test_run_units_sets_up_once_and_resumes(tmp_path):
    items = [{"i": i} for i in range(5)]
    config = {"run": "a"}
    w = Counting()
    recs = list(run_units(LocalRunner(), w, items, work=tmp_path / "w", config=config))
    assert w.setups == 1 and w.seen == [0, 1, 2, 3, 4]
    assert [r["i"] for r in recs] == [0, 1, 2, 3, 4] and not any(r["reused"] for r in recs)
    for r in recs:
        with np.load(r["path"]) as z:
            assert (z["x"] == r["i"]).all()
    # an interrupted run: two units lost; the rerun computes only those, in item order
    for i in (1, 3):
        (tmp_path / "w" / f"{unit_key(config, items[i])}.npz").unlink()
    w2 = Counting()
    recs2 = list(run_units(LocalRunner(), w2, items, work=tmp_path / "w", config=config))
    assert w2.seen == [1, 3] and w2.setups == 1
    assert [(r["i"], r["reused"]) for r in recs2] == [(0, True), (1, False), (2, True), (3, False), (4, True)]
    # everything finished: no worker is set up at all
    w3 = Counting()
    assert all(r["reused"] for r in run_units(LocalRunner(), w3, items, work=tmp_path / "w", config=config))
    assert w3.setups == 0
    # another configuration is another set of units
    w4 = Counting()
    list(run_units(LocalRunner(), w4, items[:2], work=tmp_path / "w", config={"run": "b"}))
    assert w4.seen == [0, 1]
    assert not [p for p in (tmp_path / "w").iterdir() if p.suffix not in (".npz", ".json")]  # no temporaries


def test_a_factory_still_runs_once_per_worker():
    built = []

    def factory():
        built.append(1)
        return lambda item: {"y": item["i"] * 2}

    assert [r["y"] for r in LocalRunner().map(factory, [{"i": 1}, {"i": 2}])] == [2, 4]
    assert built == [1]


def test_anchor_worker_travels_as_its_specs():
    from tacodata.stages.imagine import AnchorWorker

    w = AnchorWorker("/data/anchored", "sim", "idvm:ckpt", k1=2, horizon=4, seed=0, camera="observation.images.front",
                     src=object(), generator=object(), labeler=object())
    back = pickle.loads(pickle.dumps(w))
    assert (back.src, back.generator, back.labeler) == (None, None, None)
    assert (back.root, back.generator_spec, back.model_spec, back.k1) == ("/data/anchored", "sim", "idvm:ckpt", 2)
    assert w.src is not None  # the local worker keeps what it was given

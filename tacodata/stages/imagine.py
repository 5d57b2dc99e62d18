"""imagine: K1 candidate corrections per anchor (CONTRACT §4, paper §3.2 "Imagine" and "Label").

For each anchor (τ, t) of ``anchors.parquet`` the generator samples K1 segments of T = H + 1
frames, one per seed; frame 0 of each is the real anchor frame. The labelling model (the IDVM)
then gives every candidate frame its ``action`` and ``progress_pred``.

Seeds are independent and recorded: candidate j of anchor (τ, t) gets
``SeedSequence([seed, τ, t]).generate_state(K1)[j]``, so a candidate can be regenerated alone.

Work is done per anchor. Each finished anchor leaves a unit file (npz) in a work directory beside
the output, named by a hash of its inputs and of the configuration; a rerun of the same command
skips finished units and so resumes after an interruption with the same result. The candidates
dataset is written (through the dataset layer's append path) only when every unit is done; the
work directory is removed afterwards.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.errors import BadParameter, TacoError
from tacodata.runners import LocalRunner, run_units
from tacodata.stats import Stats

LABEL_CHANNELS = ("action", "progress_pred")


def candidate_seeds(seed: int, episode: int, frame: int, k1: int) -> list[int]:
    return [int(s) for s in np.random.SeedSequence([seed, episode, frame]).generate_state(k1)]


class SegmentDataset:
    """A generated segment as a one-episode, in-memory dataset: what a progress model reads of a
    dataset (cameras, features, ``frames(episode, camera)``, ``column(name)``)."""

    root = "<imagined segment>"

    def __init__(self, frames: np.ndarray, columns: dict[str, np.ndarray], camera: str, fps: int):
        self._frames, self._columns = frames, columns
        self.camera_keys, self.fps = [camera], fps
        self.features = {camera: {"dtype": "video", "shape": list(frames.shape[1:])},
                         **{k: {"dtype": str(v.dtype), "shape": list(v.shape[1:]) or [1]} for k, v in columns.items()}}
        self.lengths = np.array([len(frames)])
        self.num_episodes, self.num_frames = 1, len(frames)

    def frames(self, episode: int = 0, camera: str | None = None) -> np.ndarray:
        return self._frames

    def column(self, name: str) -> np.ndarray:
        if name not in self._columns:
            raise TacoError(f"an imagined segment has no column {name!r} (it has: {', '.join(self._columns)})")
        return self._columns[name]

    def episode_slice(self, episode: int = 0) -> slice:
        return slice(0, self.num_frames)


class SegmentInput:
    """A generated segment seen by a progress model (the EpisodeInput interface)."""

    imagined = True
    episode = 0

    def __init__(self, frames: np.ndarray, tactile: np.ndarray, state: np.ndarray | None, fps: int,
                 camera: str = "observation.images.front"):
        cols = {"observation.tactile": tactile} | ({"observation.state": state} if state is not None else {})
        self.dataset = SegmentDataset(frames, cols, camera, fps)
        self.frames, self.tactile, self.length = frames, tactile, len(frames)

    def column(self, name: str) -> np.ndarray:
        return self.dataset.column(name)


def run_anchor(src, generator, labeler, anchor_row: dict, *, k1: int, horizon: int, seed: int,
               camera: str, scene: str | None = None) -> dict[str, np.ndarray]:
    """One work unit: K1 labelled candidates of one anchor, stacked as arrays. ``scene``: the task
    ``src`` was recorded in (:func:`tacodata.sim.env.recorded_task`), read from it when not given."""
    from tacodata.backends import Anchor
    from tacodata.sim.env import recorded_task

    e, t = int(anchor_row["episode_index"]), int(anchor_row["frame_index"])
    row = src.episode_slice(e).start + t
    has_state = "observation.state" in src.features
    anchor = Anchor(
        episode=e, frame=t, task=src.episode_task(e), image=src.frames(e, camera)[t],
        tactile=src.column("observation.tactile")[row],
        state=src.column("observation.state")[row] if has_state else None,
        sim_state=src.column("observation.sim_state")[row] if "observation.sim_state" in src.features else None,
        progress=float(src.column("progress_pred")[row]), fps=src.fps,
        scene=recorded_task(src) if scene is None else scene)
    seeds = candidate_seeds(seed, e, t, k1)
    segments = generator.sample(anchor, seeds, horizon)
    if len(segments) != k1:
        raise TacoError(f"generator {generator.name}: {len(segments)} segments for {k1} seeds")
    n_t = horizon + 1
    out: dict[str, list] = {"frames": [], "tactile": [], "state": [], "action": [], "progress_pred": []}
    extras: dict[str, list] = {}
    for j, seg in enumerate(segments):
        if seg.frames.shape[0] != n_t or seg.tactile.shape != (n_t, 12):
            raise TacoError(f"generator {generator.name}: segment {j} has {seg.frames.shape[0]} frames and tactile "
                            f"{seg.tactile.shape}; expected {n_t} frames and ({n_t}, 12)")
        frames = seg.frames.copy()
        frames[0] = anchor.image  # frame 0 is the real anchor frame
        tactile = np.asarray(seg.tactile, dtype=np.float32).copy()
        tactile[0] = anchor.tactile
        state = None
        if seg.state is not None:
            state = np.asarray(seg.state, dtype=np.float32).copy()
            if anchor.state is not None:
                state[0] = anchor.state
        actions, progress = labeler.predict(SegmentInput(frames, tactile, state, src.fps, camera))
        if actions is None:
            actions = seg.extra.get("action.commanded")
            if actions is None:
                raise TacoError(f"the labelling model {labeler.name!r} predicts no actions and the generator "
                                "gives none; use a model that estimates actions (idvm:CKPT)")
        out["frames"].append(frames)
        out["tactile"].append(tactile)
        out["state"].append(state if state is not None else np.zeros((n_t, 0), np.float32))
        out["action"].append(np.asarray(actions, dtype=np.float32))
        out["progress_pred"].append(np.asarray(progress, dtype=np.float32).reshape(n_t))
        for k, v in seg.extra.items():
            extras.setdefault(k, []).append(np.asarray(v, dtype=np.float32))
    arrays = {k: np.stack(v) for k, v in out.items()}
    arrays.update({f"extra/{k}": np.stack(v) for k, v in extras.items()})
    arrays["seeds"] = np.array(seeds, dtype=np.int64)
    arrays["anchor"] = np.array([e, t], dtype=np.int64)
    arrays["anchor_progress"] = np.array([anchor.progress])
    arrays["anchor_state"] = (np.asarray(anchor.state, dtype=np.float64) if anchor.state is not None
                              else np.zeros(0))
    return arrays


class AnchorWorker:
    """One anchor's candidates (arrays) per item, for :func:`tacodata.runners.run_units`.

    Built from specs, so it pickles to a Ray actor, whose ``setup()`` opens the dataset and
    resolves the generator and the labelling model once; a local run passes the objects it has.
    """

    def __init__(self, root: str, generator_spec: str, model_spec: str, *, k1: int, horizon: int, seed: int,
                 camera: str, src=None, generator=None, labeler=None):
        self.root, self.generator_spec, self.model_spec = root, generator_spec, model_spec
        self.k1, self.horizon, self.seed, self.camera = k1, horizon, seed, camera
        self.src, self.generator, self.labeler = src, generator, labeler
        self.scene: str | None = None   # setup reads it from src once

    def __getstate__(self) -> dict:  # what travels to an actor: the specs, never a built backend
        return {**self.__dict__, "src": None, "generator": None, "labeler": None}

    def setup(self) -> None:
        from tacodata.backends import Generator, ProgressModel, resolve

        if self.src is None:
            self.src = td.open(self.root)
        if self.generator is None:
            self.generator = resolve(self.generator_spec, Generator)
        if self.labeler is None:
            self.labeler = resolve(self.model_spec, ProgressModel)
        from tacodata.sim.env import recorded_task

        self.scene = recorded_task(self.src)   # once, not per anchor

    def __call__(self, row: dict) -> dict[str, np.ndarray]:
        return run_anchor(self.src, self.generator, self.labeler, row, k1=self.k1, horizon=self.horizon,
                          seed=self.seed, camera=self.camera, scene=self.scene)


def imagine(src, generator, labeler, *, out: Path, k1: int = 32, horizon: int = 48, seed: int = 0,
            generator_spec: str = "", model_spec: str = "", progress=None, on_unit=None, runner=None):
    """Candidates for every anchor of ``src`` (a dataset written by anchor, with progress_pred).

    ``runner`` (``tacodata.runners``) decides where the anchors run; the default runs them here.
    A Ray runner builds the generator and the model from ``generator_spec``/``model_spec`` in
    each actor.
    """
    out = td.check_target(Path(out), [src])
    for name, value in (("k1", k1), ("horizon", horizon)):
        if value < 1:
            raise BadParameter(name, f"must be at least 1, got {value}")
    anchors = src.sidecar("anchors")
    if anchors is None:
        raise TacoError(f"{src.root}: no anchors (run `tacodata anchor` first)")
    src.require("observation.tactile", "progress_pred")
    if not src.camera_keys:
        raise TacoError(f"{src.root}: the dataset has no camera to condition the generator on")
    camera = src.camera_keys[0]
    rows = [{"episode_index": int(r["episode_index"]), "frame_index": int(r["frame_index"])}
            for r in anchors.to_pylist()]
    if not rows:
        raise TacoError(f"{src.root}: the anchors table is empty (no failed rollout has a stall)")
    config = {"source": (src.lineage or {}).get("id") or str(Path(src.root).resolve()),
              "generator": generator_spec or generator.name, "model": model_spec or labeler.name,
              "k1": k1, "horizon": horizon, "seed": seed}
    work = out.parent / f".{out.name}.work"
    runner = runner or LocalRunner()
    local = isinstance(runner, LocalRunner)
    if not local and (not generator_spec or not model_spec):
        raise TacoError("a distributed runner needs the generator and model specs")
    worker = AnchorWorker(str(Path(src.root).resolve()), generator_spec, model_spec, k1=k1, horizon=horizon,
                          seed=seed, camera=camera, **({"src": src, "generator": generator, "labeler": labeler}
                                                       if local else {}))
    results = run_units(runner, worker, rows, work=work, config=config,
                        resources=getattr(generator, "resources", None))
    done, reused = {}, 0
    for rec in (results if progress is None else progress(results, total=len(rows))):
        done[(rec["episode_index"], rec["frame_index"])] = Path(rec["path"])
        reused += bool(rec["reused"])
        if on_unit is not None:
            on_unit(rec, Path(rec["path"]))
    units = [done[(r["episode_index"], r["frame_index"])] for r in rows]

    episodes, feats = _episodes(src, units, camera)
    params = {**config, "anchors": len(rows), "candidates": len(episodes)}
    result = td.append_episodes(None, episodes, out, stage="imagine", params=params, fps=src.fps, features=feats,
                                robot_type=src.info.get("robot_type"), allow_nonfinite=True,
                                video_info=src.features[camera].get("info"),
                                sidecars={"robot.json": src.robot} if src.robot else None, parents=[src],
                                stage_stats=Stats({"anchors": len(rows), "candidates": len(episodes),
                                                   "anchors reused from an interrupted run": reused}))
    shutil.rmtree(work, ignore_errors=True)
    return result


def _episodes(src, units: list[Path], camera: str):
    """Candidate episodes (and their features) from the finished units, in anchor order."""
    feats = {camera: {k: v for k, v in src.features[camera].items() if k != "info"},
             "observation.tactile": src.features["observation.tactile"]}
    episodes = []
    for path in units:
        with np.load(path) as z:
            a = {k: z[k] for k in z.files}
        e, t = (int(x) for x in a["anchor"])
        has_state = a["state"].shape[-1] > 0
        for j, s in enumerate(a["seeds"]):
            cols = {camera: a["frames"][j], "observation.tactile": a["tactile"][j], "action": a["action"][j],
                    "progress_pred": a["progress_pred"][j]}
            if has_state:
                cols["observation.state"] = a["state"][j]
            for k in a:
                if k.startswith("extra/"):
                    cols[k.removeprefix("extra/")] = a[k][j]
            p = a["progress_pred"][j]
            side = {"source": "imagined", "outcome": "unknown", "parent_episode": e, "anchor_frame": t,
                    "seed": int(s), "gain": float(p[-1] - a["anchor_progress"][0]),
                    "anchor_progress": float(a["anchor_progress"][0])}
            if len(a["anchor_state"]):
                side["anchor_state"] = a["anchor_state"].tolist()
            episodes.append(td.Episode(cols, src.episode_task(e), side))
    first = episodes[0].columns
    if "observation.state" in first:
        feats["observation.state"] = src.features.get("observation.state") or {
            "dtype": "float32", "shape": [first["observation.state"].shape[1]], "names": None}
    feats["action"] = {**src.features.get("action", {"names": None}), "dtype": "float32", "shape": [7]}
    feats["progress_pred"] = {"dtype": "float32", "shape": [1], "names": None}
    for k, v in first.items():
        if k not in feats:
            feats[k] = {"dtype": "float32", "shape": [v.shape[1]] if v.ndim > 1 else [1], "names": None}
    return episodes, feats

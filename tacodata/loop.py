"""The TACO loop (the paper's Algorithm 1) from a recipe: ``tacodata run RECIPE -o DIR``.

Per iteration k, each stage's output is a version under ``DIR/iter-k/``:

    source → annotated → progress → anchored → candidates → kept → labelled → train
             (idvm/ : the value model;  bounds.json : tactile bounds)

- ``source``: k = 1, the recipe's data (simulated, or a dataset given by path, which is read
  in place); k > 1 and a simulated recipe: fresh rollouts of the base policy with another seed
  (the policy itself is trained outside tacodata, so the same base policy stands in for the
  updated one); a dataset recipe reuses its rollouts.
- the value model (IDVM) is trained on the annotated real data of iteration 1 and refitted
  between iterations on the real data of every iteration so far; the ``oracle`` backend needs
  no training. The vtdit generator is refitted the same way; the sim generator has nothing to fit.
- ``train`` is D_train: iteration 1's labelled set, then each later iteration's appended.

A rerun of the same command resumes: a finished version (stage outputs are renamed into place
only when complete) is reused, imagine resumes from its finished anchors.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from tacodata.errors import TacoError

DEFAULTS = {
    "iterations": 1,
    "anchor": {"window": 5, "eps": 0.01, "max_anchors": 10},
    "imagine": {"k1": 32, "horizon": 48, "seed": 0},
    "calibrate": {"sources": ["demo"], "quantile": 0.001, "margin": 0.25, "floor": 0.05},
    "filter": {"k2": 8, "tau_p": 0.0, "workspace": None},
    "label": {"ratio": None, "seed": 0},
    "backends": {"value": {"type": "idvm", "train": {}}, "generator": {"type": "sim", "train": {}}},
    "runner": "local",
}


def merge_recipe(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_recipe(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def inside(root: Path, rel: str, where: str) -> Path:
    """A path from a recipe, resolved inside the recipe's directory (CONTRACT §7)."""
    from tacodata.paths import resolve_inside

    return resolve_inside(root, rel, where, "recipe")


def load_recipe(path: Path) -> dict:
    import yaml

    from tacodata.schemas import validate

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise TacoError(f"{path}: file not found") from None
    except yaml.YAMLError as exc:
        raise TacoError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise TacoError(f"{path}: a recipe is a mapping")
    validate(doc, "recipe", str(path))
    recipe = merge_recipe(DEFAULTS, doc)
    recipe["_dir"] = str(path.resolve().parent)
    recipe["_path"] = str(path.resolve())
    data = recipe["data"]
    for key in ("path", "keyframes"):
        if key in data:
            data[key] = str(inside(path.resolve().parent, data[key], str(path)))
    for b in ("value", "generator"):
        ck = recipe["backends"][b].get("checkpoint")
        if ck:
            recipe["backends"][b]["checkpoint"] = str(inside(path.resolve().parent, ck, str(path)))
    return recipe


class Loop:
    """Runs a recipe's iterations under ``out``; every step is skipped when its output exists."""

    def __init__(self, recipe: dict, out: Path, *, runner: str | None = None, log=None, progress=None):
        self.r = recipe
        self.out = Path(out)
        self.runner = runner or recipe.get("runner", "local")
        self.log = log or (lambda msg: None)
        self.progress = progress
        self.summaries: list[dict] = []

    # ---- helpers ---------------------------------------------------------------------------------
    def _step(self, name: str, path: Path, make):
        import tacodata.dataset as td

        if path.exists():
            self.log(f"{name}: reusing {path}")
            return td.open(path) if (path / "meta" / "info.json").is_file() else path
        t0 = time.perf_counter()
        result = make(path)
        self.log(f"{name}: {time.perf_counter() - t0:.1f} s → {path}")
        return result

    def _source(self, k: int, d: Path):
        import tacodata.dataset as td

        data = self.r["data"]
        if "path" in data:
            return td.open(data["path"])
        sim = {"demos": 4, "rollouts": 8, "size": 96, "length": None, "seed": 0, **data["sim"]}

        def make(path):
            from tacodata.sim import generate

            # later iterations collect rollouts only (the demonstrations are in D_train already)
            return generate(sim["task"], path, demos=sim["demos"] if k == 1 else 0, rollouts=sim["rollouts"],
                            seed=sim["seed"] + 1000 * (k - 1), size=sim["size"], length=sim["length"], progress=False)

        return self._step("source", d / "source", make)

    def _value_model(self, k: int, d: Path, real: list):
        """(spec, backend) of the value model for iteration k."""
        from tacodata.backends import resolve

        v = self.r["backends"]["value"]
        if v["type"] == "oracle":
            return "oracle", resolve("oracle")
        if v.get("checkpoint") and k == 1:
            return f"idvm:{v['checkpoint']}", resolve(f"idvm:{v['checkpoint']}")
        path = d / "idvm"

        def fit(data, tmp):
            from tacodata.models.train import TrainOptions, train

            defaults = {"steps": 300, "batch_size": 32, "image_size": 64}
            train(data, tmp, TrainOptions(**{**defaults, **v.get("train", {})}))

        self._step("idvm train", path, lambda p: self._fit(fit, real, d, p))
        return f"idvm:{path}", resolve(f"idvm:{path}")

    def _fit(self, fit, real: list, d: Path, path: Path) -> Path:
        """Train a model on the real data of every iteration so far into ``path``, via a
        temporary directory renamed when the checkpoint is complete."""
        data = real[0] if len(real) == 1 else self._concat_real(real, d / "real")
        tmp = path.with_name(f".{path.name}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        fit(data, tmp)
        tmp.rename(path)
        return path

    def _concat_real(self, real: list, path: Path):
        import tacodata.dataset as td

        if path.exists():
            return td.open(path)
        keep = [k for k in real[0].features if k not in ("progress_pred", "advantage", "action_pred")
                and real[0].features[k]["dtype"] != "video" and all(k in r.features for r in real)
                and k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")]
        return td.concatenate([(r, {}) for r in real], path, stage="aggregate-real", keep=keep)

    def _generator(self, k: int, d: Path, real: list):
        from tacodata.backends import resolve

        g = self.r["backends"]["generator"]
        if g["type"] == "sim":
            return "sim", resolve("sim")
        if g.get("checkpoint") and k == 1:
            return f"vtdit:{g['checkpoint']}", resolve(f"vtdit:{g['checkpoint']}")
        path = d / "vtdit"

        def fit(data, tmp):
            from dataclasses import fields

            from tacodata.models.vtdit import VTDiTConfig
            from tacodata.models.vtdit_train import TrainOptions, train

            options = dict(g.get("train", {}))
            arch = {f.name for f in fields(VTDiTConfig)}
            # the generator samples the horizon it was trained on
            cfg = VTDiTConfig(**{"horizon": self.r["imagine"]["horizon"],
                                 **{k: v for k, v in options.items() if k in arch}})
            train(data, tmp, cfg, TrainOptions(**{k: v for k, v in options.items() if k not in arch}))

        self._step("vtdit train", path, lambda p: self._fit(fit, real, d, p))
        return f"vtdit:{path}", resolve(f"vtdit:{path}")

    # ---- one iteration ---------------------------------------------------------------------------
    def iteration(self, k: int, annotated_so_far: list, train_prev):
        import numpy as np

        import tacodata.dataset as td
        from tacodata.stages.anchor import anchor
        from tacodata.stages.annotate import annotate, load_keyframes
        from tacodata.stages.calibrate import calibrate
        from tacodata.stages.filter import Workspace, filter_candidates
        from tacodata.stages.imagine import imagine
        from tacodata.stages.label import label, parse_ratio
        from tacodata.stages.progress import progress

        d = self.out / f"iter-{k}"
        d.mkdir(parents=True, exist_ok=True)
        r = self.r
        src = self._source(k, d)
        kf = load_keyframes(Path(r["data"]["keyframes"])) if r["data"].get("keyframes") else None
        ann = self._step("annotate", d / "annotated",
                         lambda p: annotate(src, kf, out=p, subtasks=len(r["subtasks"])))
        real = [*annotated_so_far, ann]
        spec, model = self._value_model(k, d, real)
        prog = self._step("progress", d / "progress", lambda p: progress(ann, model, out=p, spec=spec))
        a = r["anchor"]
        anc = self._step("anchor", d / "anchored", lambda p: anchor(prog, out=p, window=a["window"], eps=a["eps"],
                                                                     max_anchors=a["max_anchors"]))
        n_anchors = anc.sidecar("anchors").num_rows
        kept = None
        summary = {"iteration": k, "episodes": src.num_episodes,
                   "failed_rollouts": sum(1 for s, o in zip(src.episodes_sidecar["source"].to_pylist(),
                                                          src.episodes_sidecar["outcome"].to_pylist(), strict=True)
                                          if s == "rollout" and o == "failure"),
                   "anchors": n_anchors, "candidates": 0, "kept": 0, "value_model": spec}
        if n_anchors:
            gspec, gen = self._generator(k, d, real)
            im = r["imagine"]
            try:
                cands = self._step("imagine", d / "candidates", lambda p: imagine(
                    anc, gen, model, out=p, k1=im["k1"], horizon=im["horizon"], seed=im["seed"] + k - 1,
                    generator_spec=gspec, model_spec=spec, progress=self.progress, runner=self._runner))
            finally:
                if hasattr(gen, "close"):
                    gen.close()
            summary["candidates"] = cands.num_episodes
            c = r["calibrate"]
            bounds_path = d / "bounds.json"

            def make_bounds(p):
                base = real[0]  # the demonstrations are in iteration 1's data
                doc = calibrate(base, sources=tuple(c["sources"]), quantile=c["quantile"], margin=c["margin"],
                                floor=c["floor"])
                p.write_text(json.dumps(doc, indent=2))
                return p

            self._step("calibrate", bounds_path, make_bounds)
            bounds = json.loads(bounds_path.read_text())
            f = r["filter"]
            ws = Workspace.parse(",".join(map(str, f["workspace"]))) if f["workspace"] else None
            try:
                kept = self._step("filter", d / "kept", lambda p: filter_candidates(
                    cands, out=p, bounds=bounds, k2=f["k2"], tau_p=f["tau_p"], workspace=ws, runner=self._runner)[0])
            except TacoError as exc:
                if "none of" not in str(exc):
                    raise
                self.log(f"filter: {exc}")
                kept = None
            summary["kept"] = kept.num_episodes if kept is not None else 0
        lb = r["label"]
        ratio = parse_ratio(lb["ratio"]) if lb["ratio"] and kept is not None else None
        lab = self._step("label", d / "labelled", lambda p: label(anc, out=p, corrections=kept, ratio=ratio,
                                                                  seed=lb["seed"]))
        if train_prev is None:
            train = lab
        else:
            keep = [n for n in lab.features if n in train_prev.features and lab.features[n]["dtype"] != "video"
                    and n not in ("timestamp", "frame_index", "episode_index", "index", "task_index")]
            train = self._step("aggregate", d / "train",
                               lambda p: td.concatenate([(train_prev, {}), (lab, {})], p, stage="aggregate", keep=keep))
        y = train.column("advantage")
        summary.update(train_episodes=train.num_episodes, train_frames=train.num_frames,
                       label_positive_share=round(float(np.mean(y)), 4), train=str(train.root))
        return ann, train, summary

    def run(self, iterations: int | None = None) -> list[dict]:
        from tacodata.runners import get_runner

        self._runner = get_runner(self.runner)
        try:
            return self._run(iterations)
        finally:
            self._runner.close()

    def _run(self, iterations: int | None) -> list[dict]:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "recipe.json").write_text(json.dumps({k: v for k, v in self.r.items() if not k.startswith("_")},
                                                         indent=2))
        annotated, train = [], None
        for k in range(1, (iterations or self.r["iterations"]) + 1):
            ann, train, summary = self.iteration(k, annotated, train)
            annotated.append(ann)
            self.summaries.append(summary)
        (self.out / "summary.json").write_text(json.dumps(self.summaries, indent=2))
        return self.summaries

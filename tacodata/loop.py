"""The TACO loop (the paper's Algorithm 1) from a recipe: ``tacodata run RECIPE -o DIR``.

The data follows Algorithm 1 (docs/run.md):

- the **annotated set** (``data.path``, or the simulator's demos and annotated scripted
  episodes): annotated once under ``DIR/base/``; it trains the first value model U₀ (the IDVM)
  and, for a trainable generator, G₀; it calibrates the tactile bounds; labelled, it is
  D_train(0) and so enters D_train exactly once;
- **iteration k** reads that iteration's policy rollouts (``data.rollouts[k-1]``, or fresh
  outcome-only rollouts from the simulator), which carry only success/failure. U_{k-1} scores
  them (``progress``), anchors and t* come from p̂, the generator imagines, filter keeps,
  label writes labelled rollouts(k) + kept corrections(k), and
  D_train(k) = D_train(k−1) + that set (``iter-k/train``);
- between iterations the recipe's ``refit`` choices update U and G ("update G_ψ and U_φ"):
  see :func:`refit_value_data` and docs/run.md.

    base/{source,annotated,labelled,idvm,vtdit,bounds.json}
    iter-k/{source,progress,anchored,candidates,kept,labelled,train,refit/}

If the recipe lists fewer rollouts than ``iterations``, the iterations with data run and the
summary says which rollouts come next; a rerun with the list extended resumes. A rerun of the
same command resumes: a finished version is reused (outputs are renamed into place only when
complete), imagine resumes from its finished anchors.
"""

from __future__ import annotations

import json
import os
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
    "backends": {"value": {"type": "idvm", "train": {}, "refit": "rollouts"},
                 "generator": {"type": "sim", "train": {}, "refit": "real"}},
    "runner": "local",
}
SIM_DEFAULTS = {"demos": 4, "annotated": 8, "rollouts": 8, "size": 96, "length": None, "seed": 0}
IDVM_TRAIN_DEFAULTS = {"steps": 300, "batch_size": 32, "image_size": 64}
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# derived per version; not carried between the annotated set and the rollouts
DERIVED = ("progress", "progress_pred", "advantage", "action_pred")
# generators the loop trains itself when the recipe gives no checkpoint
TRAINABLE = ("vtdit",)
NEEDED = ("observation.tactile", "action")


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
    """A recipe, schema-checked, merged over the defaults, its paths resolved and its backends
    named (unknown backend → error before any work)."""
    import yaml

    from tacodata.schemas import validate

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise TacoError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise TacoError(f"{path}: is a directory, not a recipe file") from None
    except yaml.YAMLError as exc:
        raise TacoError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise TacoError(f"{path}: a recipe is a mapping")
    for b in ("value", "generator"):
        if "token" in ((doc.get("backends") or {}).get(b) or {}):
            raise TacoError(f"{path}: backends.{b}.token: a token never goes in a recipe file; "
                            f"name the environment variable that holds it with token_env")
    validate(doc, "recipe", str(path))
    recipe = merge_recipe(DEFAULTS, doc)
    root = path.resolve().parent
    recipe["_dir"], recipe["_path"] = str(root), str(path.resolve())
    data = recipe["data"]
    for key in ("path", "keyframes"):
        if key in data:
            data[key] = str(inside(root, data[key], f"{path}: data.{key}"))
    if "rollouts" in data and "path" not in data:
        raise TacoError(f"{path}: data.rollouts needs data.path (the annotated set); a sim recipe makes its own")
    rollouts = []
    for i, item in enumerate(data.get("rollouts") or []):
        item = {"path": item} if isinstance(item, str) else dict(item)
        item["path"] = str(inside(root, item["path"], f"{path}: data.rollouts[{i}]"))
        if item.get("outcomes"):
            item["outcomes"] = str(inside(root, item["outcomes"], f"{path}: data.rollouts[{i}].outcomes"))
        rollouts.append(item)
    data["rollouts"] = rollouts
    if "sim" in data:
        data["sim"] = {**SIM_DEFAULTS, **data["sim"]}
    for b in ("value", "generator"):
        spec = recipe["backends"][b]
        if spec.get("checkpoint"):
            spec["checkpoint"] = str(inside(root, spec["checkpoint"], f"{path}: backends.{b}.checkpoint"))
        check_backend(b, spec, str(path))
    return recipe


def check_backend(role: str, spec: dict, where: str) -> None:
    """The backend's name is registered (built in or an installed plug-in)."""
    from tacodata.backends import available

    names = available()
    if spec["type"] not in names:
        raise TacoError(f"{where}: backends.{role}.type: unknown backend {spec['type']!r}; "
                        f"available: {', '.join(sorted(names))}")
    if spec["type"] == "remote" and not spec.get("url"):
        raise TacoError(f"{where}: backends.{role}: the remote generator needs url: http://HOST:PORT")
    env = spec.get("token_env")
    if env and env not in os.environ:
        raise TacoError(f"{where}: backends.{role}.token_env: environment variable {env} is not set")


def backend_spec(spec: dict) -> str:
    """The registry spec string a recipe's backend entry names: ``type[:checkpoint|url|arg]``."""
    arg = spec.get("checkpoint") or spec.get("url") or spec.get("arg")
    return f"{spec['type']}:{arg}" if arg else spec["type"]


def build_backend(spec: dict):
    from tacodata.backends import resolve

    if spec["type"] == "remote":
        from tacodata.backends.remote import RemoteGenerator

        token = os.environ[spec["token_env"]] if spec.get("token_env") else None
        return RemoteGenerator(spec["url"], token=token)
    return resolve(backend_spec(spec))


# ---- kernels --------------------------------------------------------------------------------------------
def pseudo_progress(pred, outcome: str, onset: int):
    """A progress target for a rollout that carries only its outcome, from the value model's p̂
    (the signed-target rule of the paper's §3.1 applied with the estimated onset t*):

    - success: the running maximum of clip(p̂, 0, 1), rescaled to end at 1;
    - failure with t*: the running maximum up to t*, held, and negated from t* on.

    A failure with no estimated onset (empty A) has no target: None.
    """
    import numpy as np

    p = np.maximum.accumulate(np.clip(np.asarray(pred, dtype=np.float64), 0.0, 1.0))
    if outcome == "success":
        return (p / p[-1] if p[-1] > 1e-6 else np.linspace(0.0, 1.0, len(p))).astype(np.float32)
    if onset < 0:
        return None
    p[onset:] = -p[onset]
    return p.astype(np.float32)


class Loop:
    """Runs a recipe's iterations under ``out``; every step is skipped when its output exists."""

    def __init__(self, recipe: dict, out: Path, *, runner: str | None = None, log=None, progress=None):
        self.r = recipe
        self.out = Path(out)
        self.runner = runner or recipe.get("runner", "local")
        self.log = log or (lambda msg: None)
        self.progress = progress
        self.summaries: list[dict] = []
        self.pending: dict | None = None

    # ---- helpers ---------------------------------------------------------------------------------
    def _step(self, name: str, path: Path, make):
        import tacodata.dataset as td

        if path.exists():
            self.log(f"{name}: reusing {path}")
            return td.open(path) if td.is_dataset(path) else path
        t0 = time.perf_counter()
        result = make(path)
        self.log(f"{name}: {time.perf_counter() - t0:.1f} s → {path}")
        return result

    def _fit(self, name: str, path: Path, fit, data):
        """Train a model into ``path`` through a temporary directory renamed when complete."""
        import shutil

        def make(p):
            tmp = p.with_name(f".{p.name}.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            fit(data() if callable(data) else data, tmp)
            tmp.rename(p)
            return p

        return self._step(name, path, make)

    def _concat(self, parts: list, path: Path, stage: str, extra: list[dict] | None = None, carry=()):
        """The non-video features every part shares (derived columns dropped unless given or in ``carry``)."""
        import tacodata.dataset as td

        extra = extra or [{} for _ in parts]
        given = set().union(*(e.keys() for e in extra), carry)
        keep = [k for k in parts[0].features if parts[0].features[k]["dtype"] != "video"
                and k not in INDEX_COLUMNS and (k not in DERIVED or k in given)
                and all(k in p.features or k in e for p, e in zip(parts, extra, strict=True))]
        return self._step(stage, path, lambda p: td.concatenate(list(zip(parts, extra, strict=True)), p,
                                                                  stage=stage, keep=keep))

    # ---- data -----------------------------------------------------------------------------------
    def _annotated_source(self):
        import tacodata.dataset as td

        data = self.r["data"]
        if "path" in data:
            return td.open(data["path"])
        sim = data["sim"]

        def make(path):
            from tacodata.sim import generate

            return generate(sim["task"], path, demos=sim["demos"], rollouts=sim["annotated"], seed=sim["seed"],
                            size=sim["size"], length=sim["length"], progress=False)

        return self._step("source", self.out / "base" / "source", make)

    def available_iterations(self) -> int:
        data = self.r["data"]
        return len(data["rollouts"]) if "path" in data else 10**9

    def _rollouts(self, k: int, d: Path):
        """Iteration k's policy rollouts, outcome-only (source = rollout, success/failure)."""
        import tacodata.dataset as td
        from tacodata.stages.annotate import load_outcomes, outcomes

        data = self.r["data"]
        if "sim" in data:
            sim = data["sim"]

            def make(path):
                import inspect

                from tacodata.sim import generate

                # the policy is not trained inside tacodata yet: the base policy collects every iteration
                kw = dict(demos=0, rollouts=sim["rollouts"], seed=sim["seed"] + 1000 * k, size=sim["size"],
                          length=sim["length"], progress=False)
                if "outcome_only" in inspect.signature(generate).parameters:
                    return generate(sim["task"], path, outcome_only=True, **kw)
                full = generate(sim["task"], d / "simulated", **kw)
                side = full.episodes_sidecar.to_pylist()
                return outcomes(full, {r["episode_index"]: r["outcome"] for r in side}, out=path, where="sim")

            return self._step("rollouts", d / "source", make)
        item = data["rollouts"][k - 1]
        src = td.open(item["path"])
        if item.get("outcomes"):
            doc = load_outcomes(Path(item["outcomes"]))
            return self._step("outcomes", d / "source", lambda p: outcomes(src, doc, out=p, where=item["outcomes"]))
        check_rollouts(src, f"data.rollouts[{k - 1}]")
        return src

    # ---- models -----------------------------------------------------------------------------------
    def _value_model(self, base: Path, annotated):
        v = self.r["backends"]["value"]
        if v["type"] != "idvm" or v.get("checkpoint"):
            return backend_spec(v), build_backend(v)
        return self._train_idvm(base / "idvm", annotated)

    def _train_idvm(self, path: Path, data):
        from tacodata.backends import resolve

        def fit(ds, tmp):
            from tacodata.models.train import TrainOptions, train

            train(ds, tmp, TrainOptions(**{**IDVM_TRAIN_DEFAULTS, **self.r["backends"]["value"].get("train", {})}))

        self._fit("idvm train", path, fit, data)
        return f"idvm:{path}", resolve(f"idvm:{path}")

    def _generator(self, base: Path, real):
        """(spec, backend) of G₀: a given checkpoint, or one trained on the annotated set."""
        g = self.r["backends"]["generator"]
        if g["type"] not in TRAINABLE or g.get("checkpoint"):
            return backend_spec(g), build_backend(g)
        return self._train_vtdit(base / "vtdit", real)

    def _train_vtdit(self, path: Path, data):
        from tacodata.backends import resolve

        g = self.r["backends"]["generator"]

        def fit(ds, tmp):
            from dataclasses import fields

            from tacodata.models.vtdit import VTDiTConfig
            from tacodata.models.vtdit_train import TrainOptions, train

            options = dict(g.get("train", {}))
            arch = {f.name for f in fields(VTDiTConfig)}
            # the generator samples the horizon it was trained on
            cfg = VTDiTConfig(**{"horizon": self.r["imagine"]["horizon"],
                                 **{k: v for k, v in options.items() if k in arch}})
            train(ds, tmp, cfg, TrainOptions(**{k: v for k, v in options.items() if k not in arch}))

        self._fit("vtdit train", path, fit, data)
        return f"vtdit:{path}", resolve(f"vtdit:{path}")

    def _refit(self, k: int, d: Path, annotated, anchored: list, value, generator):
        """U_k and G_k for iteration k + 1, on the data the recipe's ``refit`` choices name."""
        v, g = self.r["backends"]["value"], self.r["backends"]["generator"]
        if v["type"] == "idvm" and v.get("refit") == "rollouts":
            value = self._train_idvm(d / "refit" / "idvm", lambda: self._value_refit_data(d, annotated, anchored))
        if g["type"] in TRAINABLE and g.get("refit") == "real":
            generator = self._train_vtdit(d / "refit" / "vtdit",
                                          lambda: self._concat([annotated, *anchored], d / "refit" / "real",
                                                               "aggregate-real"))
        return value, generator

    def _value_refit_data(self, d: Path, annotated, anchored: list):
        """The annotated set plus every iteration's rollouts so far, the rollouts with the
        :func:`pseudo_progress` target; failures without an estimated onset are left out."""
        import numpy as np

        import tacodata.dataset as td

        parts, extra = [annotated], [{"progress": annotated.column("progress")}]
        for j, anc in enumerate(anchored, start=1):
            side = anc.episodes_sidecar.to_pylist()
            pred = anc.column("progress_pred")
            targets, keep = {}, []
            for r in side:
                e = r["episode_index"]
                t = pseudo_progress(pred[anc.episode_slice(e)], r["outcome"], int(r.get("estimated_onset", -1)))
                if t is not None:
                    targets[e] = t
                    keep.append(e)
            if not keep:
                continue
            sub = anc if len(keep) == anc.num_episodes else self._step(
                "refit subset", d / "refit" / f"rollouts-{j}",
                lambda p, anc=anc, keep=keep: td.select_episodes(anc, keep, p, stage="refit-subset"))
            parts.append(sub)
            extra.append({"progress": np.concatenate([targets[e] for e in keep]).astype(np.float32)})
        if len(parts) == 1:
            return annotated
        return self._concat(parts, d / "refit" / "value-data", "aggregate-value", extra)

    # ---- the annotated set ----------------------------------------------------------------------------
    def prepare(self):
        """base/: the annotated set, its labels (D_train(0)), U₀ and the tactile bounds."""
        from tacodata.stages.annotate import annotate, load_keyframes
        from tacodata.stages.calibrate import calibrate
        from tacodata.stages.label import label

        base = self.out / "base"
        base.mkdir(parents=True, exist_ok=True)
        r = self.r
        src = self._annotated_source()
        kf = load_keyframes(Path(r["data"]["keyframes"])) if r["data"].get("keyframes") else None
        ann = self._step("annotate", base / "annotated",
                         lambda p: annotate(src, kf, out=p, subtasks=len(r["subtasks"])))
        labelled = self._step("label", base / "labelled", lambda p: label(ann, out=p))
        c = r["calibrate"]
        bounds_path = base / "bounds.json"

        def make_bounds(p):
            from tacodata.dataset import atomic_write_text

            doc = calibrate(ann, sources=tuple(c["sources"]), quantile=c["quantile"], margin=c["margin"],
                            floor=c["floor"])
            atomic_write_text(p, json.dumps(doc, indent=2))
            return p

        self._step("calibrate", bounds_path, make_bounds)
        return ann, labelled, json.loads(bounds_path.read_text())

    # ---- one iteration ---------------------------------------------------------------------------
    def iteration(self, k: int, src, value, generator, bounds: dict, train_prev):
        import numpy as np

        from tacodata.errors import NothingKept
        from tacodata.stages.anchor import anchor
        from tacodata.stages.filter import Workspace, filter_candidates
        from tacodata.stages.imagine import imagine
        from tacodata.stages.label import label, parse_ratio
        from tacodata.stages.progress import progress

        d = self.out / f"iter-{k}"
        r = self.r
        spec, model = value
        prog = self._step("progress", d / "progress", lambda p: progress(src, model, out=p, spec=spec))
        check_same_source(prog, src, k)
        a = r["anchor"]
        anc = self._step("anchor", d / "anchored", lambda p: anchor(prog, out=p, window=a["window"], eps=a["eps"],
                                                                     max_anchors=a["max_anchors"]))
        n_anchors = anc.sidecar("anchors").num_rows
        side = src.episodes_sidecar.to_pylist()
        summary = {"iteration": k, "rollouts": src.num_episodes, "source": str(src.root),
                   "rollout_success": round(sum(s["outcome"] == "success" for s in side) / max(1, len(side)), 4),
                   "failed_rollouts": sum(s["outcome"] == "failure" for s in side),
                   "anchors": n_anchors, "candidates": 0, "kept": 0, "value_model": spec}
        kept = None
        if n_anchors:
            gspec, gen = generator
            im = r["imagine"]
            cands = self._step("imagine", d / "candidates", lambda p: imagine(
                anc, gen, model, out=p, k1=im["k1"], horizon=im["horizon"], seed=im["seed"] + k - 1,
                generator_spec=gspec, model_spec=spec, progress=self.progress, runner=self._runner))
            summary["candidates"] = cands.num_episodes
            summary["generator"] = gspec
            f = r["filter"]
            ws = Workspace.parse(",".join(map(str, f["workspace"]))) if f["workspace"] else None
            try:
                kept = self._step("filter", d / "kept", lambda p: filter_candidates(
                    cands, out=p, bounds=bounds, k2=f["k2"], tau_p=f["tau_p"], workspace=ws, runner=self._runner)[0])
            except NothingKept as exc:
                self.log(f"filter: {exc}")
                summary["rejections"] = dict(exc.reasons)
            summary["kept"] = kept.num_episodes if kept is not None else 0
        lb = r["label"]
        ratio = parse_ratio(lb["ratio"]) if lb["ratio"] and kept is not None else None
        lab = self._step("label", d / "labelled", lambda p: label(anc, out=p, corrections=kept, ratio=ratio,
                                                                  seed=lb["seed"]))
        train = self._concat([train_prev, lab], d / "train", "aggregate", carry=("advantage",))
        y = train.column("advantage")
        sources = train.episodes_sidecar["source"].to_pylist()
        summary.update(train_episodes=train.num_episodes, train_frames=train.num_frames,
                       train_imagined=sources.count("imagined"),
                       label_positive_share=round(float(np.mean(y)), 4), train=str(train.root))
        return anc, train, summary

    def run(self, iterations: int | None = None) -> list[dict]:
        from tacodata.runners import get_runner

        self._runner = get_runner(self.runner)
        try:
            return self._run(iterations)
        finally:
            self._runner.close()

    def _run(self, iterations: int | None) -> list[dict]:
        from tacodata.dataset import atomic_write_text

        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / "recipe.json",
                          json.dumps({k: v for k, v in self.r.items() if not k.startswith("_")}, indent=2))
        total = iterations or self.r["iterations"]
        ann, train, bounds = self.prepare()
        value = self._value_model(self.out / "base", ann)
        generator = None
        anchored = []
        n = min(total, self.available_iterations())
        try:
            for k in range(1, n + 1):
                src = self._rollouts(k, self.out / f"iter-{k}")
                if generator is None:
                    generator = self._generator(self.out / "base", ann)
                anc, train, summary = self.iteration(k, src, value, generator, bounds, train)
                anchored.append(anc)
                self.summaries.append(summary)
                if k < total:
                    old = generator
                    value, generator = self._refit(k, self.out / f"iter-{k}", ann, anchored, value, generator)
                    if generator is not old:
                        self._close(old)
        finally:
            if generator is not None:
                self._close(generator)
        if n < total:
            self.pending = {"iteration": n + 1, "needs": f"data.rollouts[{n}]",
                            "message": f"iteration {n + 1} of {total} needs its rollouts: collect them with a policy "
                                       f"trained on {train.root}, add them as data.rollouts[{n}] and rerun"}
        doc = {"iterations": self.summaries, "train": str(train.root), "pending": self.pending}
        atomic_write_text(self.out / "summary.json", json.dumps(doc, indent=2))
        return self.summaries

    @staticmethod
    def _close(generator) -> None:
        if generator is not None and hasattr(generator[1], "close"):
            generator[1].close()


# ---- checks ---------------------------------------------------------------------------------------------
def check_rollouts(ds, where: str) -> None:
    """A rollouts dataset carries an outcome (success/failure) for every episode, and nothing else is needed."""
    side = ds.require_sidecar(f"{where} (rollouts)")
    bad = [(r["episode_index"], r["source"], r["outcome"]) for r in side.to_pylist()
           if r["source"] != "rollout" or r["outcome"] not in ("success", "failure")]
    if bad:
        e, s, o = bad[0]
        raise TacoError(f"{ds.root} ({where}): episode {e} is source={s!r}, outcome={o!r}; rollouts need "
                        f"source 'rollout' and outcome success/failure (give an outcomes JSON: data.rollouts[i].outcomes)")


def check_same_source(prog, src, k: int) -> None:
    """A reused iteration was computed from the same rollouts the recipe names now."""
    import tacodata.dataset as td

    parent = td.lineage_parent(prog)
    if parent is not None and src.lineage and prog.lineage:
        want = src.lineage["id"]
        got = (prog.lineage.get("parents") or [{}])[0].get("id")
        if got and got != want:
            raise TacoError(f"{prog.root}: iteration {k} was computed from other rollouts ({parent}); "
                            f"the recipe now names {src.root}. Use a new -o directory")


def plan(recipe: dict, out: Path, iterations: int | None = None) -> list[str]:
    """``tacodata run --check``: validate paths, columns, backends and checkpoints; the plan as
    lines. Writes nothing."""
    import tacodata.dataset as td
    from tacodata.stages.annotate import load_keyframes, load_outcomes

    r = recipe
    total = iterations or r["iterations"]
    data = r["data"]
    lines = [f"recipe {r['name']}: {total} iteration(s) → {out}"]
    if Path(out).exists() and not Path(out).is_dir():
        raise TacoError(f"{out}: exists and is not a directory")
    if "path" in data:
        ann = _open(data["path"], "data.path")
        if data.get("keyframes"):
            kf = load_keyframes(Path(data["keyframes"]))
            lines.append(f"annotated set: {ann.root} ({ann.num_episodes} episodes, keyframes {data['keyframes']},"
                         f" {len(kf.episodes)} annotated)")
        else:
            ann.require_sidecar("annotate (data.path)")
            lines.append(f"annotated set: {ann.root} ({ann.num_episodes} episodes, keyframes from its sidecar)")
        _require(ann, "data.path")
        for i, item in enumerate(data["rollouts"][:total]):
            ro = _open(item["path"], f"data.rollouts[{i}]")
            _require(ro, f"data.rollouts[{i}]", like=ann)
            if item.get("outcomes"):
                load_outcomes(Path(item["outcomes"]))
                how = f"outcomes {item['outcomes']}"
            else:
                check_rollouts(ro, f"data.rollouts[{i}]")
                how = "outcomes from its sidecar"
            lines.append(f"iteration {i + 1}: rollouts {ro.root} ({ro.num_episodes} episodes, {how})")
        for i in range(len(data["rollouts"]), total):
            lines.append(f"iteration {i + 1}: no rollouts yet (data.rollouts[{i}]); run stops before it")
    else:
        s = data["sim"]
        lines.append(f"annotated set: simulated {s['task']}: {s['demos']} demos + {s['annotated']} annotated "
                     f"scripted episodes")
        for k in range(1, total + 1):
            lines.append(f"iteration {k}: {s['rollouts']} outcome-only simulated rollouts")
    v, g = r["backends"]["value"], r["backends"]["generator"]
    for role, spec in (("value", v), ("generator", g)):
        if spec.get("checkpoint"):
            _check_checkpoint(spec, role)
    if v["type"] == "oracle":
        raise TacoError("backends.value.type: oracle reads the annotated `progress` column, which "
                        "outcome-only rollouts do not have; use idvm (or an idvm checkpoint)")
    lines.append(f"value model: {backend_spec(v) if v.get('checkpoint') or v['type'] != 'idvm' else 'idvm trained on the annotated set'}"
                 f"; refit between iterations: {v.get('refit', 'none')}")
    lines.append(f"generator: {backend_spec(g) if g['type'] not in TRAINABLE or g.get('checkpoint') else g['type'] + ' trained on the annotated set'}"
                 f"; refit: {g.get('refit', 'none') if g['type'] in TRAINABLE else 'nothing to fit'}")
    lines.append("stages per iteration: progress → anchor → imagine → filter → label → aggregate (D_train)")
    return lines


def _open(path: str, where: str):
    import tacodata.dataset as td

    p = Path(path)
    if not p.exists():
        raise TacoError(f"{where}: {p} does not exist")
    if not td.is_dataset(p):
        raise TacoError(f"{where}: {p} is not a LeRobot v3.0 dataset")
    return td.open(p)


def _require(ds, where: str, like=None) -> None:
    missing = [k for k in NEEDED if k not in ds.features]
    if not ds.camera_keys:
        missing.append("a camera (observation.images.*)")
    if missing:
        raise TacoError(f"{where}: {ds.root} lacks {', '.join(missing)}")
    if like is not None:
        other = [k for k in like.camera_keys if k not in ds.camera_keys]
        if other:
            raise TacoError(f"{where}: {ds.root} lacks camera {other[0]} of the annotated set")


def _check_checkpoint(spec: dict, role: str) -> None:
    p = Path(spec["checkpoint"])
    if not p.exists():
        raise TacoError(f"backends.{role}.checkpoint: {p} does not exist")
    try:
        build_backend(spec)
    except TacoError as exc:
        raise TacoError(f"backends.{role}.checkpoint: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - any failure to load is a bad checkpoint
        raise TacoError(f"backends.{role}.checkpoint: {p} cannot be loaded ({type(exc).__name__}: {exc})") from None

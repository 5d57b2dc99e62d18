"""The TACO loop (the paper's Algorithm 1) from a recipe: ``tacodata run RECIPE -o DIR``.

The data follows Algorithm 1 (docs/run.md):

- the **annotated set** (``data.path``, or the simulator's demos and annotated scripted
  episodes): annotated once under ``DIR/base/``; it trains the first value model U₀ (the IDVM)
  and, for a trainable generator, G₀; it calibrates the tactile bounds; labelled, it is
  D_train(0) and so enters D_train exactly once (with ``d_train.start: demos`` only its
  demonstrations are, as Algorithm 1's line 2);
- the **tactile bounds** of iteration k (``iter-k/bounds.json``) are calibrated on the annotated
  set and the policy rollouts of iterations 1..k, when ``calibrate.sources`` counts rollouts;
- **iteration k** reads that iteration's policy rollouts (``data.rollouts[k-1]``, or fresh
  outcome-only rollouts from the simulator), which carry only success/failure. U_{k-1} scores
  them (``progress``), anchors and t* come from p̂, the generator imagines, filter keeps,
  label writes labelled rollouts(k) + kept corrections(k), and
  D_train(k) = D_train(k−1) + that set (``iter-k/train``);
- between iterations the recipe's ``refit`` choices update U and G ("update G_ψ and U_φ"):
  see :func:`refit_value_data` and docs/run.md.

    base/{source,annotated,labelled,idvm,vtdit,bounds.json}
    iter-k/{source,bounds.json,progress,anchored,candidates,kept,labelled,train,refit/}

If the recipe lists fewer rollouts than ``iterations``, the iterations with data run and the
summary says which rollouts come next; a rerun with the list extended resumes. A rerun of the
same command resumes: a finished version is reused (outputs are renamed into place only when
complete), imagine resumes from its finished anchors.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import tacodata.dataset as td
from tacodata.dataset import atomic_write_text
from tacodata.errors import BadParameter, TacoError
from tacodata.recipe import (  # noqa: F401 - the loop's public names
    DEFAULTS,
    DERIVED,
    IDVM_TRAIN_DEFAULTS,
    INDEX_COLUMNS,
    TRAINABLE,
    backend_spec,
    build_backend,
    check_rollouts,
    check_same_source,
    complete,
    load_recipe,
    merge_recipe,
    plan,
)
from tacodata.stages import STAGES
from tacodata.stats import line as stats_line
from tacodata.stats import record

REPLAY_SAMPLE = 16  # kept corrections replayed per iteration for the summary's Replay Pass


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
        self.r = complete(recipe)  # a recipe built in code gets the same defaults as a file's
        self.out = Path(out)
        self.runner = runner or recipe.get("runner", "local")
        self.log = log or (lambda msg: None)
        self.progress = progress
        self.summaries: list[dict] = []
        self.pending: dict | None = None
        self.base_policy: dict | None = None
        self.base_stats: dict = {}

    # ---- helpers ---------------------------------------------------------------------------------
    def _step(self, name: str, path: Path, make, section: str | None = None):
        """Reuse ``path`` if it exists, else make it. A bad parameter is reported as the recipe key
        it came from (``section.key``), not as a CLI option."""

        if path.exists():
            self.log(f"{name}: reusing {path}")
            return td.open(path) if td.is_dataset(path) else path
        t0 = time.perf_counter()
        try:
            result = make(path)
        except BadParameter as exc:
            if section is None:
                raise
            raise exc.in_recipe(self.r.get("_path", "recipe"), section) from None
        self.log(f"{name}: {time.perf_counter() - t0:.1f} s → {path}")
        if getattr(result, "stats", None) is not None:
            self.log(stats_line(name, result.stats))
        return result

    def _fit(self, name: str, path: Path, fit, data, section: str | None = None):
        """Train a model into ``path`` through a staged path renamed when complete (td.staged_path)."""
        def make(p):
            with td.staged_path(p) as tmp:
                fit(data() if callable(data) else data, tmp)
            return p

        return self._step(name, path, make, section)

    def _concat(self, parts: list, path: Path, stage: str, extra: list[dict] | None = None, carry=()):
        """The non-video features every part shares (derived columns dropped unless given or in ``carry``)."""

        extra = extra or [{} for _ in parts]
        given = set().union(*(e.keys() for e in extra), carry)
        keep = [k for k in parts[0].features if parts[0].features[k]["dtype"] != "video"
                and k not in INDEX_COLUMNS and (k not in DERIVED or k in given)
                and all(k in p.features or k in e for p, e in zip(parts, extra, strict=True))]
        return self._step(stage, path, lambda p: td.concatenate(list(zip(parts, extra, strict=True)), p,
                                                                  stage=stage, keep=keep))

    # ---- data -----------------------------------------------------------------------------------
    def _annotated_source(self):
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

    def _rollouts(self, k: int, d: Path, policy: Path | None = None):
        """Iteration k's policy rollouts, outcome-only (source = rollout, success/failure): in
        simulation, π_{k−1} deployed on training scenes (the scripted base policy without a
        ``policy`` section)."""
        from tacodata.stages.annotate import load_outcomes, outcomes

        data = self.r["data"]
        if "sim" in data:
            sim = data["sim"]

            def make(path):
                seed = sim["seed"] + 1000 * k
                if policy is not None:
                    from tacodata.policy import load_sim_policy
                    from tacodata.sim.deploy import record

                    return record(sim["task"], load_sim_policy(policy, seed=seed), path, rollouts=sim["rollouts"],
                                  seed=seed, size=sim["size"], length=sim["length"])
                from tacodata.sim import generate

                return generate(sim["task"], path, demos=0, rollouts=sim["rollouts"], seed=seed,
                                size=sim["size"], length=sim["length"], progress=False, outcome_only=True)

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

        self._fit("idvm train", path, fit, data, "backends.value.train")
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

        self._fit("vtdit train", path, fit, data, "backends.generator.train")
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
        from tacodata.stages.label import label

        base = self.out / "base"
        base.mkdir(parents=True, exist_ok=True)
        r = self.r
        src = self._annotated_source()
        kf = load_keyframes(Path(r["data"]["keyframes"])) if r["data"].get("keyframes") else None
        ann = self._step("annotate", base / "annotated",
                         lambda p: annotate(src, kf, out=p, subtasks=len(r["subtasks"])))
        labelled = self._step("label", base / "labelled", lambda p: label(ann, out=p, onsets="annotated"))
        bounds = self._calibrate(base / "bounds.json", ann)
        self.base_stats = {name: record(ds.stats) for name, ds in (("annotate", ann), ("label", labelled))
                           if ds.stats is not None}
        return ann, labelled, bounds

    def _calibrate(self, path: Path, ann, rollouts=()) -> dict:
        """The bounds document at ``path``, calibrated with the recipe's ``calibrate`` section on the
        annotated set and ``rollouts``."""
        from tacodata.stages.calibrate import calibrate

        kw = STAGES["calibrate"].kwargs(self.r["calibrate"])

        def make(p):
            atomic_write_text(p, json.dumps(calibrate(ann, also=tuple(rollouts), **kw), indent=2))
            return p

        self._step("calibrate", path, make, "calibrate")
        return json.loads(path.read_text())

    def _bounds(self, d: Path, ann, rollouts: list, base: dict) -> dict:
        """Iteration k's tactile bounds: calibrated on the annotated set and every policy rollout
        so far (iterations 1..k), when the recipe's ``calibrate.sources`` counts rollouts. The
        rollouts are real physics too, and they reach the contact states that the candidates
        start from (docs/run.md); otherwise the annotated set's bounds."""
        if "rollout" not in self.r["calibrate"]["sources"]:
            return base
        return self._calibrate(d / "bounds.json", ann, rollouts)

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
                                                                     max_anchors=a["max_anchors"]), "anchor")
        n_anchors = anc.sidecar("anchors").num_rows
        side = src.episodes_sidecar.to_pylist()
        summary = {"iteration": k, "rollouts": src.num_episodes, "source": str(src.root),
                   "rollout_success": round(sum(s["outcome"] == "success" for s in side) / max(1, len(side)), 4),
                   "failed_rollouts": sum(s["outcome"] == "failure" for s in side),
                   "anchors": n_anchors, "candidates": 0, "kept": 0, "value_model": spec,
                   "bounds_episodes": (bounds.get("source") or {}).get("episodes")}
        kept = None
        if n_anchors:
            gspec, gen = generator
            im = r["imagine"]
            cands = self._step("imagine", d / "candidates", lambda p: imagine(
                anc, gen, model, out=p, k1=im["k1"], horizon=im["horizon"], seed=im["seed"] + k - 1,
                generator_spec=gspec, model_spec=spec, progress=self.progress, runner=self._runner), "imagine")
            summary["candidates"] = cands.num_episodes
            summary["generator"] = gspec
            f = r["filter"]
            def make_kept(p):  # parsed here, so a bad workspace is reported as the recipe's filter.workspace
                ws = Workspace.parse(",".join(map(str, f["workspace"]))) if f["workspace"] else None
                return filter_candidates(cands, out=p, bounds=bounds, k2=f["k2"], tau_p=f["tau_p"], workspace=ws,
                                         runner=self._runner)[0]

            try:  # the kept version records its stats; _step logs them
                kept = self._step("filter", d / "kept", make_kept, "filter")
            except NothingKept as exc:
                self.log(f"filter: {exc}")
                summary["rejections"] = dict(exc.reasons)
            summary["kept"] = kept.num_episodes if kept is not None else 0
            if kept is not None:
                summary["rejections"] = {k: v for k, v in (kept.lineage["params"].get("rejected") or {}).items()
                                         if k != "kept"}
                summary.update(self._replay(kept, d / "replay.json"))
            # the filter's stats from what its version records, so a resumed run reports the same
            valid = summary["kept"] + summary.get("rejections", {}).get("ranked out", 0)
            filter_stats = {"counts": {"candidates": cands.num_episodes, "valid": valid, "kept": summary["kept"]},
                            "dropped": summary.get("rejections", {})}
        lb = r["label"]
        lab = self._step("label", d / "labelled", lambda p: label(
            anc, out=p, corrections=kept, ratio=parse_ratio(lb["ratio"]) if lb["ratio"] and kept is not None else None,
            seed=lb["seed"], before_onset=lb["before_onset"]), "label")
        summary["stats"] = {name: record(ds.stats) for name, ds in (("progress", prog), ("anchor", anc))}
        if n_anchors:
            summary["stats"].update(imagine=record(cands.stats), filter=filter_stats)
        summary["stats"]["label"] = record(lab.stats)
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
        total = iterations or self.r["iterations"]
        for line in plan(self.r, self.out, iterations):  # every path, column and backend, before any work
            self.log(line)
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / "recipe.json",
                          json.dumps({k: v for k, v in self.r.items() if not k.startswith("_")}, indent=2))
        ann, labelled, bounds = self.prepare()
        value = self._value_model(self.out / "base", ann)
        train = self._d_train0(labelled)
        policy = self._warm_start(labelled) if self.r.get("policy") else None
        if policy is not None:
            self.base_policy = self._evaluate(policy, self.out / "base" / "eval.json")
        generator = None
        anchored, rollouts = [], []
        n = min(total, self.available_iterations())
        try:
            for k in range(1, n + 1):
                d = self.out / f"iter-{k}"
                src = self._rollouts(k, d, policy)
                rollouts.append(src)
                if generator is None:
                    generator = self._generator(self.out / "base", ann)
                anc, train, summary = self.iteration(k, src, value, generator,
                                                     self._bounds(d, ann, rollouts, bounds), train)
                if policy is not None:  # π_k by CFG-RL on D_train(k), from π_{k−1}
                    summary["rollout_policy"] = str(policy)
                    policy = self._policy("policy train", d / "policy", train, policy)
                    summary.update(self._evaluate(policy, d / "eval.json") or {"policy": str(policy)})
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
            who = f"the policy {policy}" if policy is not None else f"a policy trained on {train.root}"
            self.pending = {"iteration": n + 1, "needs": f"data.rollouts[{n}]",
                            "message": f"iteration {n + 1} of {total} needs its rollouts: collect them with {who}, "
                                       f"add them as data.rollouts[{n}] and rerun"}
        doc = {"iterations": self.summaries, "train": str(train.root), "pending": self.pending,
               "base_policy": self.base_policy, "base_stats": self.base_stats}
        atomic_write_text(self.out / "summary.json", json.dumps(doc, indent=2))
        return self.summaries

    def _replay(self, kept, path: Path) -> dict:
        """Replay Pass of (a seeded sample of) the kept corrections in MuJoCo (docs/replay.md)."""

        if not path.exists():
            from tacodata.stages.replay import replay_pass

            atomic_write_text(path, json.dumps(replay_pass(kept, sample=REPLAY_SAMPLE), indent=2))
        doc = json.loads(path.read_text())
        return {"replay_pass": doc["rate"], "replayed": doc["n"], "replay_failures": doc["failures"]}

    # ---- the policy (CFG-RL) ----------------------------------------------------------------------
    def _policy(self, name: str, path: Path, data, init: Path | None, steps: int | None = None,
                options: dict | None = None) -> Path:
        """π trained on ``data`` into ``path`` (warm-started from ``init``: knowledge insulation
        freezes its image trunk), then evaluated on held-out scenes in simulation. ``options``:
        ``TacoConfig`` fields over ``policy.train.options`` for this run alone."""
        from tacodata.policy import train_policy

        p = self.r["policy"]
        opts = {**p["train"], **({"steps": steps} if steps else {})}
        if options:
            opts["options"] = {**(opts.get("options") or {}), **options}
        self._step(name, path, lambda out: train_policy(data() if callable(data) else data, out, init=init,
                                                        **opts))
        return path

    def _evaluate(self, policy: Path, path: Path) -> dict | None:
        """Success rate, Wilson 95 % interval and task score of ``policy`` on held-out seeds."""
        if "sim" not in self.r["data"]:
            return None

        if not path.exists():
            from tacodata.policy import load_sim_policy
            from tacodata.sim.deploy import evaluate

            sim, ev = self.r["data"]["sim"], self.r["policy"]["eval"]
            t0 = time.perf_counter()
            res = evaluate(sim["task"], load_sim_policy(policy, seed=ev["seed"]), episodes=ev["episodes"],
                           seed=ev["seed"], size=sim["size"], length=sim["length"])
            atomic_write_text(path, json.dumps(res, indent=2))
            self.log(f"policy eval: {time.perf_counter() - t0:.1f} s → {path} (success {res['success_rate']:.0%})")
        else:
            self.log(f"policy eval: reusing {path}")
        res = json.loads(path.read_text())
        return {"policy": str(policy), "policy_success": res["success_rate"], "policy_wilson95": res["wilson95"],
                "policy_task_score": res["task_score"], "policy_eval_episodes": res["episodes"]}

    def _demos(self, labelled, why: str):
        """base/demos: the labelled annotated set's demonstrations (y = 1), D_demo."""
        demos = [r["episode_index"] for r in labelled.episodes_sidecar.to_pylist() if r["source"] == "demo"]
        if not demos:
            raise TacoError(f"{why}: the annotated set has no demonstrations (source = demo)")
        return self._step("demos", self.out / "base" / "demos",
                          lambda p: td.select_episodes(labelled, demos, p, stage="demos"))

    def _d_train0(self, labelled):
        """D_train(0) (contract §8): the labelled annotated set, or with ``d_train.start: demos``
        only its demonstrations, as Algorithm 1's line 2 (D_train ← D_demo)."""
        if self.r["d_train"]["start"] == "demos":
            return self._demos(labelled, "d_train.start: demos")
        return labelled

    def _warm_start(self, labelled) -> Path:
        """π₀ on the demonstrations (y = 1), Algorithm 1's warm start."""
        data = self._demos(labelled, "policy: π₀'s warm start")
        p = self.r["policy"]
        return self._policy("policy warm start", self.out / "base" / "policy", data, None, p.get("warm_start_steps"),
                            p.get("warm_start_options"))

    @staticmethod
    def _close(generator) -> None:
        if generator is not None and hasattr(generator[1], "close"):
            generator[1].close()

"""Recipes for ``tacodata run``: loading (schema, defaults, paths inside the recipe's directory,
backends named), and ``--check`` (:func:`plan`), which validates everything a run will need and
writes nothing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import tacodata.dataset as td
from tacodata.errors import RecipeChanged, TacoError


def _defaults() -> dict:
    """Stage tunables from the stages' own signatures (tacodata.stages.STAGES), plus the loop's."""
    from tacodata.stages import defaults

    return {"iterations": 1, **defaults(),
            "backends": {"value": {"type": "idvm", "train": {}, "refit": "rollouts"},
                         "generator": {"type": "sim", "train": {}, "refit": "real"}},
            "d_train": {"start": "annotated"},
            "runner": "local"}


DEFAULTS = _defaults()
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
    complete(recipe)
    if "sim" in data:
        from tacodata.sim import TASKS

        if data["sim"]["task"] not in TASKS:
            raise TacoError(f"{path}: data.sim.task: unknown task {data['sim']['task']!r}; "
                            f"available: {', '.join(sorted(TASKS))}")
    if recipe.get("policy") is not None:
        from inspect import signature

        from tacodata.policy.training import check_policy_options, train_policy

        known = set(signature(train_policy).parameters) - {"dataset", "out", "init", "progress"}
        unknown = sorted(set(recipe["policy"]["train"]) - known)
        if unknown:
            raise TacoError(f"{path}: policy.train: unknown option {unknown[0]!r}; known: {', '.join(sorted(known))}")
        train = recipe["policy"]["train"]
        given = {k: train[k] for k in ("chunk_size", "n_action_steps", "flow_steps") if train.get(k) is not None}
        train_opts, warm = train.get("options") or {}, recipe["policy"].get("warm_start_options") or {}
        for key, opts in (("policy.train.options", train_opts), ("policy.warm_start_options", {**train_opts, **warm})):
            try:  # names and values (π₀'s fields) now, not after the annotated set is made
                check_policy_options(opts, values_with=given)
            except TacoError as exc:
                raise TacoError(f"{path}: {key}: {exc}") from None
    for b in ("value", "generator"):
        spec = recipe["backends"][b]
        if spec.get("checkpoint"):
            spec["checkpoint"] = str(inside(root, spec["checkpoint"], f"{path}: backends.{b}.checkpoint"))
        check_backend(b, spec, str(path))
    return recipe


def complete(recipe: dict) -> dict:
    """Fill the defaults a merge over :data:`DEFAULTS` cannot (the simulator's data, the policy
    section, the rollouts list), in place; for recipes from files and from code alike."""
    data = recipe["data"]
    data.setdefault("rollouts", [])
    if "sim" in data:
        data["sim"] = {**SIM_DEFAULTS, **data["sim"]}
    if recipe.get("policy") is not None:
        recipe["policy"] = {"train": {}, **recipe["policy"]}
        recipe["policy"]["eval"] = {"episodes": 50, "seed": 0, **(recipe["policy"].get("eval") or {})}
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
    if spec["type"] == "sim":   # cheap to build (no scene until it samples): its argument is checked now
        try:
            build_backend(spec)
        except TacoError as exc:
            raise TacoError(f"{where}: backends.{role}: {exc}") from None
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


# ---- checks ---------------------------------------------------------------------------------------------
# Recipe keys a rerun may change: none of them changes what a finished version holds
# (iterations and data.rollouts extend the run; threads and the runner only change the speed).
RESUME_FREE = ("name", "iterations", "runner")


def _flat(doc, key: str = "") -> dict:
    if isinstance(doc, dict):
        return {k: v for name, sub in doc.items() if not name.startswith("_")
                for k, v in _flat(sub, f"{key}.{name}" if key else name).items()}
    return {key: doc}


def recipe_changes(old: dict, new: dict) -> list[str]:
    """What differs between the recipe a run directory was made with (its ``recipe.json``) and the
    one a rerun gives, as ``key: old → new`` lines. A rerun reuses every finished version as it
    is, so any other change would mix two recipes' outputs in one run. Free: :data:`RESUME_FREE`,
    any ``threads``, and ``data.rollouts`` extended (its old entries unchanged). A key the old
    recipe lacks (a tacodata that predates it) counts as unchanged while the new value is its
    default."""
    new = json.loads(json.dumps({k: v for k, v in new.items() if not k.startswith("_")}))
    old_roll, new_roll = old.get("data", {}).get("rollouts", []), new.get("data", {}).get("rollouts", [])
    out = []
    if new_roll[:len(old_roll)] != old_roll:
        out.append(f"data.rollouts: {old_roll} → {new_roll} (only appending to the list resumes)")
    a, b, defaults = _flat(old), _flat(new), _flat(json.loads(json.dumps(DEFAULTS)))
    for k in sorted(set(a) | set(b)):
        if k.startswith("data.rollouts") or k in RESUME_FREE or k.rsplit(".", 1)[-1] == "threads":
            continue
        if k not in a and k in defaults and b.get(k) == defaults[k]:
            continue
        if a.get(k, "(unset)") != b.get(k, "(unset)"):
            out.append(f"{k}: {a.get(k, '(unset)')} → {b.get(k, '(unset)')}")
    return out


def check_same_recipe(recipe: dict, out: Path) -> None:
    """A rerun into a run directory gives the recipe that directory was made with (:func:`recipe_changes`)."""
    prev = Path(out) / "recipe.json"
    if not prev.is_file():
        return
    try:
        old = json.loads(prev.read_text())
    except json.JSONDecodeError as exc:
        raise TacoError(f"{prev}: not valid JSON ({exc.msg}); the run directory is damaged, use a new -o") from None
    changes = recipe_changes(old, recipe)
    if changes:
        more = f" (and {len(changes) - 1} more)" if len(changes) > 1 else ""
        raise RecipeChanged(f"{out} was made with another recipe: {changes[0]}{more}. A rerun reuses its finished "
                        f"versions as they are; rerun with the recipe in {prev}, or write to a new -o")


def check_rollouts(ds, where: str) -> None:
    """A rollouts dataset carries an outcome (success/failure) for every episode, and nothing else is needed."""
    side = ds.require_sidecar(f"{where} (rollouts)")
    bad = [(r["episode_index"], r["source"], r["outcome"]) for r in side.to_pylist()
           if r["source"] != "rollout" or r["outcome"] not in ("success", "failure")]
    if bad:
        e, s, o = bad[0]
        raise TacoError(f"{ds.root} ({where}): episode {e} is source={s!r}, outcome={o!r}; rollouts need "
                        f"source 'rollout' and outcome success/failure (or give data.rollouts[i].outcomes)")


def check_same_source(prog, src, k: int) -> None:
    """A reused iteration was computed from the same rollouts the recipe names now."""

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
    from tacodata.stages.annotate import load_keyframes, load_outcomes

    r = recipe
    total = iterations or r["iterations"]
    data = r["data"]
    lines = [f"recipe {r['name']}: {total} iteration(s) → {out}"]
    if Path(out).exists() and not Path(out).is_dir():
        raise TacoError(f"{out}: exists and is not a directory")
    check_same_recipe(r, out)
    kf = None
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
    _check_parameters(r)
    lines.append(_d_train_line(r, ann if "path" in data else None, kf))
    v, g = r["backends"]["value"], r["backends"]["generator"]
    for role, spec in (("value", v), ("generator", g)):
        if spec.get("checkpoint"):
            _check_checkpoint(spec, role)
    if v["type"] == "oracle":
        raise TacoError("backends.value.type: oracle reads the annotated `progress` column, which "
                        "outcome-only rollouts do not have; use idvm (or an idvm checkpoint)")
    given_v = v.get("checkpoint") or v["type"] != "idvm"
    lines.append(f"value model: {backend_spec(v) if given_v else 'idvm trained on the annotated set'}; "
                 f"refit between iterations: {v.get('refit', 'none') if v['type'] == 'idvm' else 'none'}")
    given_g = g["type"] not in TRAINABLE or g.get("checkpoint")
    lines.append(f"generator: {backend_spec(g) if given_g else g['type'] + ' trained on the annotated set'}; "
                 f"refit: {'nothing to fit' if given_g else g.get('refit', 'none')}")
    cal = r["calibrate"]["sources"]
    lines.append("tactile bounds: calibrated on the annotated set's " + " and ".join(cal) + " episodes"
                 + ("; again each iteration, with the iterations' rollouts so far" if "rollout" in cal else ""))
    stages = "progress → anchor → imagine → filter → label → aggregate (D_train)"
    pol = r.get("policy")
    if pol:
        stages += " → policy train (CFG-RL, from π_{k−1})"
        where = (f"deployed in simulation; each π_k evaluated on {pol['eval']['episodes']} held-out scenes"
                 if "sim" in data else "deploy π_k on your robot to collect the next rollouts")
        warm = ", ".join(f"{k}={v}" for k, v in (pol.get("warm_start_options") or {}).items())
        lines.append(f"policy: π₀ warm-started on the demos{f' ({warm})' if warm else ''}; {where}")
    lines.append(f"stages per iteration: {stages}")
    return lines


def _d_train_line(r: dict, ann=None, kf=None) -> str:
    """What D_train(0) is (contract §8); ``d_train.start: demos`` needs demonstrations in the
    annotated set, which a real one marks in its sidecar or keyframes file (source = demo; a
    simulated one has ``data.sim.demos`` ≥ 1 by the schema)."""
    if r["d_train"]["start"] == "annotated":
        return "D_train(0): the whole annotated set, labelled with its annotated onsets"
    from tacodata.stages.annotate import annotated_sources

    if ann is not None and "demo" not in annotated_sources(ann, kf):
        raise TacoError("d_train.start: demos needs demonstrations in the annotated set (data.path), and "
                        "none of its episodes has source = demo; mark them (source: demo in the keyframes "
                        "file or the episodes sidecar) or use start: annotated")
    return "D_train(0): the annotated set's demonstrations (y = 1), as Algorithm 1's line 2"


def _open(path: str, where: str):
    p = Path(path)
    if not p.exists():
        raise TacoError(f"{where}: {p} does not exist")
    if not td.is_dataset(p):
        raise TacoError(f"{where}: {p} is not a LeRobot v3.0 dataset")
    return td.open(p)


def _require(ds, where: str, like=None) -> None:
    """The inputs the stages declare (tacodata.stages.STAGES), and what the IDVM trains on."""
    from tacodata.stages import STAGES

    STAGES["progress"].check_input(ds, f"{where}: {ds.root}")
    missing = [k for k in NEEDED if k not in ds.features]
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
        if spec["type"] == "wan":  # 5B parameters: check the files, not the model
            from tacodata.models.wan import WanConfig, check_base, read_config

            cfg = WanConfig.from_dict(read_config(p)["config"], str(p))
            base = Path(cfg.base).expanduser()
            check_base(base if base.is_absolute() else p / base)
            return
        build_backend(spec)
    except TacoError as exc:
        raise TacoError(f"backends.{role}.checkpoint: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - any failure to load is a bad checkpoint
        raise TacoError(f"backends.{role}.checkpoint: {p} cannot be loaded ({type(exc).__name__}: {exc})") from None


def _check_parameters(r: dict) -> None:
    """The stage parameters a schema cannot judge, parsed as the stages will (errors name the recipe key)."""
    import math

    from tacodata.errors import BadParameter
    from tacodata.stages.filter import Workspace
    from tacodata.stages.label import parse_ratio

    where = r.get("_path", "recipe")
    checks = (("filter", lambda: Workspace.parse(",".join(map(str, r["filter"]["workspace"])))
               if r["filter"]["workspace"] else None),
              ("label", lambda: parse_ratio(r["label"]["ratio"])))
    for section, check in checks:
        try:
            check()
        except BadParameter as exc:
            raise exc.in_recipe(where, section) from None
    for key in ("eps",):
        if not math.isfinite(r["anchor"][key]):
            raise BadParameter(key, f"must be finite, got {r['anchor'][key]}").in_recipe(where, "anchor")

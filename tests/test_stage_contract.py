"""The stage declarations (tacodata.stages.STAGES) are the one place defaults live: the recipe
defaults, the recipe schema and the CLI options agree with them; declared inputs are checked."""

from __future__ import annotations

import inspect

import pytest

from tacodata.schemas import load_schema
from tacodata.stages import STAGES, defaults

CLI = {"anchor": "tacodata.commands.stages:anchor", "imagine": "tacodata.commands.imagine:imagine",
       "calibrate": "tacodata.commands.filter:calibrate", "filter": "tacodata.commands.filter:filter",
       "label": "tacodata.commands.stages:label"}


def _cli_defaults(target: str) -> dict:
    import importlib

    module, _, attr = target.partition(":")
    fn = getattr(importlib.import_module(module), attr)
    return {name: p.default for name, p in inspect.signature(fn).parameters.items()}


def _norm(value):
    if isinstance(value, str) and "," in value:  # comma-separated CLI lists
        return value.split(",")
    return list(value) if isinstance(value, tuple) else value


@pytest.mark.parametrize("name", [n for n, s in STAGES.items() if s.params])
def test_defaults_agree_everywhere(name):
    from tacodata.recipe import DEFAULTS

    stage = STAGES[name]
    want = stage.defaults()
    assert DEFAULTS[name] == want
    schema = load_schema("recipe")["properties"][name]["properties"]
    assert set(schema) == set(stage.params), f"recipe schema {name} keys vs the stage's tunables"
    for key, value in want.items():
        if "default" in schema[key]:
            assert schema[key]["default"] == value, (name, key)
    cli = _cli_defaults(CLI[name])
    for key, kw in stage.params.items():
        if kw in cli:
            assert _norm(cli[kw]) == _norm(want[key]), (name, key, cli[kw], want[key])


@pytest.mark.parametrize("name", sorted(CLI))
def test_every_shared_option_has_the_functions_default(name):
    """An option the command passes to the stage under the same name (not only the recipe's
    tunables, e.g. filter's --command-margin) has the stage function's default."""
    fn = inspect.signature(STAGES[name].load()).parameters
    shared = {kw: d for kw, d in _cli_defaults(CLI[name]).items()
              if kw in fn and fn[kw].default is not inspect.Parameter.empty and d is not None}
    assert shared, name
    for kw, d in shared.items():
        assert _norm(d) == _norm(fn[kw].default), (name, kw, d, fn[kw].default)


def test_every_stage_loads_and_declares_its_io():
    for name, stage in STAGES.items():
        assert callable(stage.load()), name
        assert stage.adds or stage.adds_sidecars or stage.output == "file", name
    assert set(defaults()) == {n for n, s in STAGES.items() if s.params}


def test_declared_inputs_are_checked(lerobot_ds):
    import tacodata.dataset as td
    from tacodata.errors import MissingColumn

    ds = td.open(lerobot_ds)
    STAGES["progress"].check_input(ds)  # cameras and tactile: fine
    with pytest.raises(MissingColumn, match="anchor needs progress_pred"):
        STAGES["anchor"].check_input(ds)

"""The stages of the TACO loop, each declared once: what it reads, what it adds, its parameters
and its resources (CONTRACT §4; docs/architecture.md).

A stage is one module with one function (``annotate(src, ..., *, out)``) that returns its new
version, and the version carries what the stage did (``version.stats``, :mod:`tacodata.stats`);
its keyword defaults are the only place a default lives. :data:`STAGES` registers it: the recipe defaults of
``tacodata run`` are read from the signatures (:func:`defaults`), ``run --check`` checks the
declared inputs, and a test proves the CLI options and the recipe schema agree with them.
Adding a stage is one module and one entry here.
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass, field

from tacodata.errors import MissingColumn
from tacodata.stats import StageStats


@dataclass(frozen=True)
class Stage:
    name: str
    function: str  # "module:function"
    requires: tuple[str, ...] = ()  # per-frame features of the input ("camera": at least one camera)
    requires_sidecars: tuple[str, ...] = ()  # meta/tacodata tables of the input
    adds: tuple[str, ...] = ()  # per-frame features it writes
    adds_sidecars: tuple[str, ...] = ()
    params: dict[str, str] = field(default_factory=dict)  # recipe key → function keyword (the tunables)
    resources: dict = field(default_factory=lambda: {"num_cpus": 1, "num_gpus": 0})
    output: str = "dataset"  # or "file" (calibrate's bounds JSON)

    def load(self):
        module, _, attr = self.function.partition(":")
        return getattr(importlib.import_module(module), attr)

    def run(self, *args, **kwargs) -> tuple[object, StageStats | None]:
        """(the new version, its stats), alike for every stage: filter returns both, the others'
        version carries its stats (``version.stats``); a file output (calibrate) has none."""
        result = self.load()(*args, **kwargs)
        if isinstance(result, tuple) and len(result) == 2 and hasattr(result[1], "as_dict"):  # filter
            return result
        return result, getattr(result, "stats", None)

    def defaults(self) -> dict:
        """{recipe key: default} from the function's signature, the one place defaults live."""
        sig = inspect.signature(self.load()).parameters
        out = {}
        for key, kw in self.params.items():
            default = sig[kw].default
            if default is inspect.Parameter.empty:
                raise TypeError(f"{self.function}: parameter {kw!r} has no default")
            out[key] = list(default) if isinstance(default, tuple) else default
        return out

    def kwargs(self, section: dict) -> dict:
        """The function's keyword arguments from a recipe section ({recipe key: value}); lists
        become tuples, as the signatures' defaults are."""
        return {kw: tuple(section[key]) if isinstance(section[key], list) else section[key]
                for key, kw in self.params.items()}

    def check_input(self, ds, where: str = "") -> None:
        """MissingColumn/MissingSidecar naming what the stage needs and ``ds`` lacks."""
        missing = [c for c in self.requires if c != "camera" and c not in ds.features]
        if "camera" in self.requires and not ds.camera_keys:
            missing.append("a camera (observation.images.*)")
        if missing:
            raise MissingColumn(f"{where or ds.root}: {self.name} needs {', '.join(missing)}")
        for name in self.requires_sidecars:
            ds.require_sidecar(self.name, name)


STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("annotate", "tacodata.stages.annotate:annotate", requires=("camera",), adds=("progress",),
          adds_sidecars=("episodes",)),
    Stage("progress", "tacodata.stages.progress:progress", requires=("camera", "observation.tactile"),
          adds=("progress_pred", "action_pred")),
    Stage("anchor", "tacodata.stages.anchor:anchor", requires=("progress_pred",), requires_sidecars=("episodes",),
          adds_sidecars=("anchors", "episodes"), params={"window": "window", "eps": "eps",
                                                         "max_anchors": "max_anchors"}),
    Stage("imagine", "tacodata.stages.imagine:imagine", requires=("camera", "observation.tactile", "progress_pred"),
          requires_sidecars=("episodes", "anchors"), adds=("observation.tactile", "action", "progress_pred"),
          adds_sidecars=("episodes",), params={"k1": "k1", "horizon": "horizon", "seed": "seed"},
          resources={"num_cpus": 1, "num_gpus": 0, "generator": True}),
    Stage("calibrate", "tacodata.stages.calibrate:calibrate", requires=("observation.tactile",),
          requires_sidecars=("episodes",), output="file",
          params={"sources": "sources", "failures": "failures", "quantile": "quantile", "margin": "margin",
                  "floor": "floor", "window": "window",
                  "residual_margin": "residual_margin", "noise_factor": "noise_factor"}),
    Stage("filter", "tacodata.stages.filter:filter_candidates", requires=("observation.tactile", "action"),
          requires_sidecars=("episodes",), adds_sidecars=("episodes", "verdicts"),
          params={"k2": "k2", "tau_p": "tau_p", "workspace": "workspace"}),
    Stage("label", "tacodata.stages.label:label", requires_sidecars=("episodes",), adds=("advantage",),
          params={"ratio": "ratio", "seed": "seed", "before_onset": "before_onset"}),
)}


def defaults() -> dict:
    """The recipe defaults of every stage with tunables: {stage: {key: default}}."""
    return {name: s.defaults() for name, s in STAGES.items() if s.params}

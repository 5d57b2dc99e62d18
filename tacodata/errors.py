"""The exceptions for mistakes a user can cause (CONTRACT §5).

Every one is a :class:`TacoError`: the CLI prints it as a single ``error: ...`` line and exits
with status 2; library callers can catch it like any exception, or catch a subclass to react to
one kind of problem without matching message text.
"""


class TacoError(Exception):
    """Bad input: a missing or malformed file, a wrong shape, an existing output path, ..."""


class BadInput(TacoError):
    """An input file, value or parameter that cannot be used as given."""


class BadParameter(BadInput):
    """A parameter value a stage cannot use. ``param`` is its keyword name; the message names it
    as a CLI option (``--max-anchors``), and the loop re-words it as a recipe key
    (``anchor.max_anchors``), so neither caller is told about the other's spelling."""

    def __init__(self, param: str, problem: str):
        self.param, self.problem = param, problem
        super().__init__(f"--{param.replace('_', '-')} {problem}")

    def in_recipe(self, where: str, section: str) -> BadInput:
        return BadInput(f"{where}: {section}.{self.param} {self.problem}")


class MissingColumn(BadInput):
    """A per-frame feature (or a sidecar column) a stage needs is absent."""


class MissingSidecar(BadInput):
    """A ``meta/tacodata`` sidecar a stage needs is absent or does not match the episodes."""


class OutputExists(TacoError):
    """The output path of a new version (or file) already exists; versions are never overwritten."""


class RecipeChanged(TacoError):
    """A rerun into a run directory gives another recipe than the one it was made with."""


class NothingKept(TacoError):
    """A stage selected no episodes; ``reasons`` counts why each was dropped (reason -> episodes)."""

    def __init__(self, message: str, reasons: dict[str, int] | None = None):
        super().__init__(message)
        self.reasons: dict[str, int] = dict(reasons or {})

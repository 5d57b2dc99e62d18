"""JSON Schemas shipped in ``schemas/`` (copied into the wheel as ``tacodata/_schemas``)."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

from tacodata.errors import TacoError

_HERE = Path(__file__).resolve().parent


def schema_path(name: str) -> Path:
    for base in (_HERE / "_schemas", _HERE.parent / "schemas"):
        path = base / f"{name}.schema.json"
        if path.is_file():
            return path
    raise FileNotFoundError(f"schema {name!r} is not installed")


@cache
def load_schema(name: str) -> dict:
    return json.loads(schema_path(name).read_text())


def validate(obj, name: str, where: str) -> None:
    """Validate ``obj`` against schema ``name``; the first problem becomes a TacoError."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(load_schema(name))
    errors = sorted(validator.iter_errors(obj), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        loc = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise TacoError(f"{where}: {loc}: {err.message}")

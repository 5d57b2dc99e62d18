"""The ingest mapping: a YAML file naming the topics of each feature (schemas/mapping.schema.json)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from tacodata.errors import TacoError

SCHEMA = Path(__file__).resolve().parents[2] / "schemas" / "mapping.schema.json"
DEFAULT_ROBOT = {"robot": "fr3", "action_space": "delta_ee", "rotation": "euler_xyz", "frame": "base"}
ACTION_NAMES = ["x", "y", "z", "rx", "ry", "rz", "gripper"]


@dataclass
class Mapping:
    """A validated mapping; ``raw`` is the YAML as a dict, ``root`` the directory it came from."""

    raw: dict
    root: Path
    path: Path | None = None
    files: list[Path] = field(default_factory=list)

    @property
    def fps(self) -> int:
        return int(self.raw["fps"])

    @property
    def image_size(self) -> tuple[int, int]:
        h, w = self.raw["image_size"]
        return int(h), int(w)

    @property
    def robot(self) -> dict:
        return {**DEFAULT_ROBOT, **self.raw.get("robot", {})}

    def max_age_s(self, stream: dict) -> float:
        """Per-stream limit, else the mapping's, else two frame periods."""
        return float(stream.get("max_age_s", self.raw.get("max_age_s", 2.0 / self.fps)))

    @property
    def state_names(self) -> list[str]:
        return list(self.raw["state"]["joints"]) + (["gripper"] if self.raw["state"].get("gripper") else [])

    @property
    def action_names(self) -> list[str]:
        return list(self.raw["action"].get("names", ACTION_NAMES))


def schema() -> dict:
    return json.loads(SCHEMA.read_text())


def validate(raw: object, where: str = "mapping") -> dict:
    """Check ``raw`` against the JSON Schema; the first problem becomes a TacoError naming its path."""
    import jsonschema

    if not isinstance(raw, dict):
        raise TacoError(f"{where}: must be a mapping (YAML object), got {type(raw).__name__}")
    validator = jsonschema.Draft202012Validator(schema())
    errors = sorted(validator.iter_errors(raw), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        loc = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise TacoError(f"{where}: {loc}: {err.message}")
    for name, spec in [("action", raw["action"]), ("tactile.left", raw["tactile"]["left"]),
                       ("tactile.right", raw["tactile"]["right"])]:
        if "field" in spec and "fields" in spec:
            raise TacoError(f"{where}: {name}: give either 'field' or 'fields', not both")
    return raw


def resolve_inside(root: Path, rel: str, where: str) -> Path:
    """``rel`` resolved inside the mapping's directory ``root`` (CONTRACT §7)."""
    from tacodata.paths import resolve_inside as inside

    return inside(root, rel, where, "mapping")


def from_dict(raw: object, root: Path | str = ".", where: str = "mapping") -> Mapping:
    """A Mapping from an already-parsed dict (a notebook's way in)."""
    raw = validate(raw, where)
    root = Path(root)
    files = [resolve_inside(root, f, where) for f in raw.get("files", [])]
    return Mapping(raw=raw, root=root, files=files)


def load_mapping(path: Path | str) -> Mapping:
    """Read and validate a mapping YAML (or JSON) file."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise TacoError(f"{path}: mapping file not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise TacoError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    m = from_dict(raw, path.parent, str(path))
    m.path = path
    return m

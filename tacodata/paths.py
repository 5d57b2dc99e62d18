"""Paths named inside a recipe or mapping stay inside its directory (CONTRACT §7)."""

from __future__ import annotations

from pathlib import Path

from tacodata.errors import TacoError


def resolve_inside(root: Path, rel: str, where: str, what: str = "file") -> Path:
    """``rel`` resolved inside ``root``; absolute paths and ``..`` escapes are refused."""
    p = Path(rel)
    if p.is_absolute():
        raise TacoError(f"{where}: path {rel!r} is absolute; paths in a {what} are relative to its directory")
    full = (Path(root) / p).resolve()
    if not full.is_relative_to(Path(root).resolve()):
        raise TacoError(f"{where}: path {rel!r} escapes the {what}'s directory {root}")
    return full

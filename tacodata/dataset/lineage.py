"""Lineage of a dataset version: ``meta/tacodata/lineage.json`` (CONTRACT §2).

The id is a content hash over every file of the version except lineage.json itself: paths and
bytes, so two versions with the same id hold the same data. Hard-linked files are hashed once
per inode and run.
"""

from __future__ import annotations

import hashlib
import os
from datetime import UTC, datetime
from pathlib import Path

from tacodata import __version__
from tacodata.dataset.layout import SIDECAR_DIR, is_dataset, read_json, write_json

LINEAGE = f"{SIDECAR_DIR}/lineage.json"
_inode_digests: dict[tuple[int, int, int, int], str] = {}


def _file_digest(path: Path) -> str:
    st = path.stat()
    key = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
    digest = _inode_digests.get(key)
    if digest is None:
        with open(path, "rb") as fh:
            digest = hashlib.file_digest(fh, "blake2b").hexdigest()
        _inode_digests[key] = digest
    return digest


def content_id(root: Path) -> str:
    """blake2b over (relative path, file digest) of every file but lineage.json, 16 hex chars."""
    h = hashlib.blake2b(digest_size=8)
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            path = Path(dirpath) / name
            rel = path.relative_to(root).as_posix()
            if rel == LINEAGE:
                continue
            h.update(rel.encode() + b"\0" + _file_digest(path).encode() + b"\n")
    return h.hexdigest()


def write_lineage(root: Path, stage: str, params: dict, parents: list[tuple[str, Path]]) -> dict:
    """Write lineage.json for a finished version in ``root`` (before it is renamed in place).

    ``parents`` are (id, final path) pairs; the path is stored as given so a chain of versions
    under one directory stays readable after the whole directory moves.
    """
    record = {
        "id": content_id(root),
        "stage": stage,
        "params": params,
        "parents": [{"id": pid, "path": str(ppath)} for pid, ppath in parents],
        "tacodata_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    write_json(root / LINEAGE, record)
    return record


def read_lineage(root: Path) -> dict | None:
    path = root / LINEAGE
    return read_json(path) if path.is_file() else None


def stored_parent(root: Path | str) -> Path | None:
    """``parents[0].path`` of ``root``'s lineage.json as written, or None (no lineage, no parent)."""
    parents = (read_lineage(Path(root)) or {}).get("parents") or []
    return Path(parents[0]["path"]) if parents and parents[0].get("path") else None


def lineage_parent(ds_or_path) -> Path | None:
    """The directory of the version ``ds_or_path`` (a Dataset or a path) was made from, or None.

    The one resolver of lineage parents: ``parents[0].path`` of lineage.json is tried as
    stored, then relative to the child's directory, then by its name beside the child, so a
    chain of versions under one directory still resolves after the whole directory moved.
    None when there is no lineage, no parent, or no dataset at any of those places.
    """
    root = Path(ds_or_path) if isinstance(ds_or_path, str | os.PathLike) else Path(ds_or_path.root)
    stored = stored_parent(root)
    if stored is None:
        return None
    for option in (stored, root.parent / stored, root.parent / stored.name):
        if is_dataset(option):
            return option
    return None


def chain(root: Path) -> list[tuple[Path, dict | None]]:
    """The versions from ``root`` back to the first one (following first parents, see
    :func:`lineage_parent`); a parent that cannot be found ends the chain as (stored path, None)."""
    out: list[tuple[Path, dict | None]] = []
    seen: set[Path] = set()
    current: Path | None = Path(root)
    while current is not None and current.resolve() not in seen:
        seen.add(current.resolve())
        record = read_lineage(current)
        out.append((current, record))
        stored = stored_parent(current)
        if stored is None:
            break
        found = lineage_parent(current)
        if found is None:
            out.append((stored, None))
        current = found
    return out

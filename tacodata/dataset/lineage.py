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
from tacodata.dataset.layout import SIDECAR_DIR, read_json, write_json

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


def chain(root: Path) -> list[tuple[Path, dict | None]]:
    """The versions from ``root`` back to the first one (following first parents).

    A parent path is tried as stored, then relative to the child's parent directory, so a
    relocated tree still resolves.
    """
    out: list[tuple[Path, dict | None]] = []
    seen: set[Path] = set()
    current: Path | None = root
    while current is not None and current.resolve() not in seen:
        seen.add(current.resolve())
        record = read_lineage(current)
        out.append((current, record))
        if not record or not record.get("parents"):
            break
        stored = Path(record["parents"][0]["path"])
        candidates = [stored, current.parent / stored.name]
        current = next((c for c in candidates if (c / "meta" / "info.json").is_file()), None)
        if current is None:
            out.append((stored, None))
    return out

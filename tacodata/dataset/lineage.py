"""Lineage of a dataset version: ``meta/tacodata/lineage.json`` (CONTRACT §2), and its manifest.

The id is a content hash over every file of the version except lineage.json and manifest.json:
relative paths and bytes, so two versions with the same id hold the same data.

Hashing every byte in each new process would make a column stage cost O(dataset bytes), most
of them videos hard-linked from the parent. So each version also keeps
``meta/tacodata/manifest.json``: for every file its blake2b digest and the (device, inode, size,
mtime) it had when hashed. A file of a new version whose stat matches an entry of a parent's
(or its own) manifest is the same inode, unchanged since (a hard link), and its digest is
reused without reading it; every other file is read. The manifest is bookkeeping, not content:
it is outside the id, and a copied dataset (new inodes) is simply hashed again.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path

from tacodata import __version__
from tacodata.dataset.layout import LINEAGE, MANIFEST, VERSION_OWN, is_dataset, read_json, write_json
from tacodata.stats import StageStats
from tacodata.stats import record as stats_record

MANIFEST_FORMAT = "tacodata-manifest/1"
_inode_digests: dict[tuple[int, int, int, int], str] = {}  # this process's, for versions without a manifest


def _stat_key(st: os.stat_result) -> tuple[int, int, int, int]:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def read_manifest(root: Path) -> dict[str, dict]:
    """The manifest's file entries (relative path -> entry), {} when absent or unreadable."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return {}
    try:
        doc = read_json(path)
    except Exception:  # noqa: BLE001 - a damaged manifest only costs a re-hash
        return {}
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT or not isinstance(doc.get("files"), dict):
        return {}
    return doc["files"]


def _known(roots: Iterable[Path]) -> dict[tuple[int, int, int, int], str]:
    """Digests by stat key from the manifests of ``roots``."""
    known = {}
    for root in roots:
        for entry in read_manifest(root).values():
            try:
                known[(entry["device"], entry["inode"], entry["size"], entry["mtime_ns"])] = entry["blake2b"]
            except (KeyError, TypeError):
                continue
    return known


def digests(root: Path, reuse_from: Iterable[Path] = ()) -> dict[str, dict]:
    """Manifest entries of every content file of ``root`` (sorted by path): digests reused from
    the manifests of ``root`` and ``reuse_from`` where the stat matches, else read and hashed.

    Plain strings and ``os`` calls, not pathlib: a version may hold thousands of files, and
    the per-file cost is all that remains once the bytes are not read.
    """
    top = os.fspath(root)
    known = _known([Path(top), *reuse_from])
    out = {}
    for dirpath, dirnames, filenames in os.walk(top):
        dirnames.sort()
        prefix = os.path.relpath(dirpath, top).replace(os.sep, "/")
        prefix = "" if prefix == "." else prefix + "/"
        for name in filenames:
            rel = prefix + name
            if rel in VERSION_OWN:
                continue
            full = os.path.join(dirpath, name)
            st = os.stat(full)
            key = _stat_key(st)
            digest = known.get(key) or _inode_digests.get(key)
            if digest is None:
                with open(full, "rb") as fh:
                    digest = hashlib.file_digest(fh, "blake2b").hexdigest()
            _inode_digests[key] = digest
            out[rel] = {"blake2b": digest, "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                        "inode": st.st_ino, "device": st.st_dev}
    return dict(sorted(out.items()))


def id_of(entries: dict[str, dict]) -> str:
    """blake2b over (relative path, file digest) of the entries in path order, 16 hex chars."""
    h = hashlib.blake2b(digest_size=8)
    for rel in sorted(entries):
        h.update(rel.encode() + b"\0" + entries[rel]["blake2b"].encode() + b"\n")
    return h.hexdigest()


def content_id(root: Path, reuse_from: Iterable[Path] = ()) -> str:
    """The content id of the version at ``root`` (see the module doc)."""
    return id_of(digests(root, reuse_from))


def write_manifest(root: Path, entries: dict[str, dict]) -> None:
    """manifest.json as a new file (never written through a hard link to a parent's)."""
    path = Path(root) / MANIFEST
    if path.exists():
        path.unlink()
    write_json(path, {"format": MANIFEST_FORMAT, "files": entries})


def write_lineage(root: Path, stage: str, params: dict, parents: list[tuple[str, Path]],
                  stage_stats: StageStats | None = None) -> dict:
    """Write lineage.json for a finished version in ``root`` (before it is renamed in place).

    ``parents`` are (id, final path) pairs; the path is stored as given so a chain of versions
    under one directory stays readable after the whole directory moves.
    """
    entries = digests(root, [Path(p) for _, p in parents])
    record = {
        "id": id_of(entries),
        "stage": stage,
        "params": params,
        "parents": [{"id": pid, "path": str(ppath)} for pid, ppath in parents],
        "tacodata_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    if stage_stats is not None:  # what the stage did (tacodata.stats), read back as Dataset.stats
        record["stats"] = stats_record(stage_stats)
    write_manifest(root, entries)
    path = root / LINEAGE
    if path.exists():
        path.unlink()
    write_json(path, record)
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

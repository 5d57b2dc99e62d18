"""Atomic output: one staging-and-rename scheme for dataset versions and single files alike.

A new version (or a file such as ``bounds.json`` or a checkpoint) is built under a hidden
name beside its target, ``.<name>.staging-<8 hex>``, and renamed into place only when it is
complete, so a reader never sees a half-written output and an interrupted run leaves nothing
that looks finished. The rename stays on one file system because the staging path is a sibling.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from tacodata.errors import BadInput, OutputExists

STAGING_MARK = ".staging-"


def staging_name(target: Path) -> Path:
    """A fresh hidden sibling of ``target`` to build it in."""
    return target.parent / f".{target.name}{STAGING_MARK}{uuid.uuid4().hex[:8]}"


def check_target(out: Path | str, inputs=()) -> Path:
    """``out`` as a Path; OutputExists if something is already there (versions are never
    overwritten), BadInput if it lies inside one of ``inputs`` (datasets or paths), which a new
    version would then modify."""
    out = Path(out)
    if out.exists() or out.is_symlink():
        raise OutputExists(f"{out}: already exists; stages write a new version, pick a new path")
    where = out.resolve()
    for src in inputs:
        root = Path(src if isinstance(src, str | os.PathLike) else src.root).resolve()
        if where == root or root in where.parents:
            raise BadInput(f"{out}: is inside the input {root}; a new version goes beside its input, not in it")
    return out


@contextlib.contextmanager
def staged_dir(target: Path | str) -> Iterator[Path]:
    """A fresh directory beside ``target``; renamed to ``target`` on success, removed on failure.

    ``target`` must not exist, before or after (OutputExists).
    """
    with staged_path(target) as tmp:
        tmp.mkdir()
        yield tmp


@contextlib.contextmanager
def staged_file(target: Path | str, *, overwrite: bool = True) -> Iterator[Path]:
    """A path beside ``target`` to write one file to; it replaces ``target`` atomically on
    success (``os.replace``) and is removed on failure. With ``overwrite=False`` an existing
    ``target`` is OutputExists."""
    target = Path(target)
    if not overwrite:
        check_target(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_name(target)
    try:
        yield tmp
        if not overwrite:
            check_target(target)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def staged_path(target: Path | str) -> Iterator[Path]:
    """A fresh sibling path that does not exist yet, for a writer that makes its output itself (a
    trainer writing a checkpoint directory); renamed to ``target`` on success, removed (file or
    directory) on failure. ``target`` must not exist, before or after (OutputExists)."""
    target = check_target(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_name(target)
    try:
        yield tmp
        check_target(target)
        os.rename(tmp, target)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        raise


def atomic_write_text(path: Path | str, text: str, *, overwrite: bool = True) -> Path:
    """Write ``text`` to ``path`` so that readers see the old file or the whole new one."""
    with staged_file(path, overwrite=overwrite) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_json(path: Path | str, obj: Any, *, overwrite: bool = True) -> Path:
    """:func:`atomic_write_text` of ``obj`` as indented JSON."""
    return atomic_write_text(path, json.dumps(obj, indent=4) + "\n", overwrite=overwrite)


def link_file(src: Path, dst: Path) -> None:
    """Hard-link ``src`` to ``dst`` (copy where linking is impossible)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def link_tree(src_root: Path, dst_root: Path, skip: Iterable[str] = ()) -> None:
    """Hard-link every file of ``src_root`` into ``dst_root`` except the relative paths and
    directory prefixes in ``skip`` and the files that describe a version itself (lineage.json,
    manifest.json: the new version writes its own). Plain ``os`` calls: the per-file cost is
    what a stage that links thousands of files pays."""
    from tacodata.dataset.layout import VERSION_OWN

    exact = {s.rstrip("/") for s in (*skip, *VERSION_OWN)}
    prefixes = tuple(s + "/" for s in exact)
    top, dst_top = os.fspath(src_root), os.fspath(dst_root)
    for dirpath, dirnames, filenames in os.walk(top):
        rel_dir = os.path.relpath(dirpath, top).replace(os.sep, "/")
        rel_dir = "" if rel_dir == "." else rel_dir + "/"
        if rel_dir and (rel_dir.rstrip("/") in exact or rel_dir.startswith(prefixes)):
            dirnames[:] = []
            continue
        made = False
        for name in filenames:
            rel = rel_dir + name
            if rel in exact or rel.startswith(prefixes):
                continue
            dst = os.path.join(dst_top, rel)
            if not made:
                os.makedirs(os.path.dirname(dst), exist_ok=True)
                made = True
            try:
                os.link(os.path.join(dirpath, name), dst)
            except OSError:
                shutil.copy2(os.path.join(dirpath, name), dst)

"""Lineage ids cost O(changed bytes): digests of hard-linked files come from the parent's manifest."""

from __future__ import annotations

import hashlib
import os
import shutil

import numpy as np
import pytest

import tacodata.dataset as td
from tacodata.dataset import layout, lineage
from tacodata.errors import BadInput

from .conftest import tree_digest


@pytest.fixture
def reads(monkeypatch):
    """The files hashed by reading them, in this process, from a cold in-process cache."""
    seen = []
    real = hashlib.file_digest

    def counting(fh, name):
        seen.append(os.path.realpath(fh.name))
        return real(fh, name)

    monkeypatch.setattr(lineage, "_inode_digests", {})
    monkeypatch.setattr(lineage.hashlib, "file_digest", counting)
    return seen


def _rel(paths, root):
    return sorted(os.path.relpath(p, os.path.realpath(root)) for p in paths)


def test_column_stage_reads_only_the_files_it_wrote(lerobot_ds, tmp_path, reads):
    src = td.open(lerobot_ds)
    a = td.with_columns(src, {"p": np.zeros(100, np.float32)}, tmp_path / "a", stage="annotate")
    assert any(p.endswith(".mp4") for p in reads)  # the first version (from lerobot) has no manifest: all read
    manifest = layout.read_json(a.root / layout.MANIFEST)
    assert manifest["format"] == lineage.MANIFEST_FORMAT
    assert "videos/observation.images.front/chunk-000/file-000.mp4" in manifest["files"]
    assert layout.LINEAGE not in manifest["files"] and layout.MANIFEST not in manifest["files"]

    reads.clear()
    lineage._inode_digests.clear()  # as in a new process
    b = td.with_columns(a, {"q": np.ones(100, np.float32)}, tmp_path / "b", stage="progress")
    # paths inside the staging directory that became b
    read = [p.split(os.sep, 1)[1] for p in _rel(reads, tmp_path)]
    written = {"data/chunk-000/file-000.parquet", "meta/info.json", "meta/stats.json",
               "meta/episodes/chunk-000/file-000.parquet"}
    assert set(read) == written  # no video, no linked sidecar or tasks file read
    # The id means what it meant: the hash of the content, as a cold full re-hash finds it.
    lineage._inode_digests.clear()
    shutil.copytree(b.root, tmp_path / "copy")  # new inodes: nothing can be reused
    reads.clear()
    assert lineage.content_id(tmp_path / "copy") == b.lineage["id"]
    assert len(reads) == len(manifest["files"])  # b adds no file, it changes four


def test_child_never_touches_parent_manifest_and_detects_changes(lerobot_ds, tmp_path):
    a = td.with_columns(td.open(lerobot_ds), {"p": np.zeros(100, np.float32)}, tmp_path / "a", stage="t")
    before = tree_digest(a.root)
    inode = os.stat(a.root / layout.MANIFEST).st_ino
    b = td.select_episodes(a, [0, 2], tmp_path / "b", stage="t")
    c = td.concatenate([(a, {}), (b, {})], tmp_path / "c", stage="t", keep=["observation.tactile", "p"])
    d = td.with_files(c, {"meta/extra.parquet": a.sidecar("episodes")}, tmp_path / "d", stage="t")
    assert tree_digest(a.root) == before and os.stat(a.root / layout.MANIFEST).st_ino == inode
    for v in (b, c, d):
        assert os.stat(v.root / layout.MANIFEST).st_ino != inode
        assert v.lineage["id"] == lineage.id_of(layout.read_json(v.root / layout.MANIFEST)["files"])
    with pytest.raises(BadInput, match="not a path"):
        td.with_files(c, {layout.MANIFEST: a.sidecar("episodes")}, tmp_path / "e", stage="t")

    # A file changed in place (same inode, new mtime) is read again: the id follows the bytes.
    copy = tmp_path / "copy"
    shutil.copytree(d.root, copy)
    lineage.write_manifest(copy, lineage.digests(copy))
    assert lineage.content_id(copy) == d.lineage["id"]
    lineage._inode_digests.clear()
    target = copy / "meta" / "extra.parquet"
    data = bytearray(target.read_bytes())
    data[-5] ^= 0xFF
    target.write_bytes(bytes(data))
    assert lineage.content_id(copy) != d.lineage["id"]

"""push: the plan, the dry run, the offline error, and the calls made to the Hub.

The Hugging Face Hub cannot be reached from these machines, so the upload itself is checked
against a recording stand-in for ``huggingface_hub.HfApi`` (the only test double here).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import tacodata.dataset as td
from tacodata.dataset.hub import plan, push
from tacodata.errors import TacoError

from .conftest import assert_user_error
from .conftest import cli as run


@pytest.fixture(scope="module")
def chain_dir(tmp_path_factory, lerobot_ds):
    base = tmp_path_factory.mktemp("runs") / "run"
    base.mkdir()
    src = td.open(lerobot_ds)
    a = td.with_columns(src, {"p": np.zeros(100, np.float32)}, base / "b-first", stage="annotate")
    td.select_episodes(a, [0, 1], base / "a-second", stage="filter")  # named to sort before its parent
    return base


def test_plan_orders_versions_by_lineage(chain_dir):
    plans = plan(chain_dir)
    assert [p.root.name for p in plans] == ["b-first", "a-second"]
    assert plans[1].tag == f"tacodata-{td.open(chain_dir / 'a-second').lineage['id']}"
    names = [n for n, _ in plans[0].files]
    assert "meta/info.json" in names and "meta/tacodata/lineage.json" in names
    assert all(not n.startswith(".") for n in names)


def test_dry_run_prints_every_file_and_uploads_nothing(chain_dir):
    res = run("push", chain_dir / "a-second", "--repo-id", "me/wipe", "--dry-run")
    assert res.returncode == 0, res.stderr
    for name, size in plan(chain_dir / "a-second")[0].files:
        assert f"{name}  {size}" in res.stdout
    assert "nothing uploaded" in res.stdout and "v3.0" in res.stdout
    assert "README.md" in res.stdout and "task_categories" in res.stdout and "### Lineage" in res.stdout


def test_offline_is_a_clear_error(chain_dir):
    assert_user_error(run("push", chain_dir, "--repo-id", "me/wipe"), "unreachable")
    assert_user_error(run("push", chain_dir, "--repo-id", "nope"), "ORG/NAME")


class RecordingApi:
    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            if name == "upload_folder":  # the folder is temporary: record what it holds at upload time
                root = Path(kwargs["folder_path"])
                kwargs["files"] = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
                kwargs["readme"] = (root / "README.md").read_text()
                return type("Info", (), {"oid": f"c{len(self.calls)}"})()
            return None
        return call


def test_push_commits_each_version_and_tags_it(chain_dir, monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    api = RecordingApi()
    plans = plan(chain_dir)
    done = push(plans, "me/wipe", branch="iter1", api=api)
    uploads = [kw for name, _, kw in api.calls if name == "upload_folder"]
    # one commit per version: exactly its files plus its dataset card
    assert [u["files"] for u in uploads] == [sorted(n for n, _ in p.files) for p in plans]
    for u, p in zip(uploads, plans, strict=True):
        assert u["readme"] == p.card and "LeRobot" in p.card and "tacodata" in p.card
        assert p.lineage_id in p.card and "codebase_version" in p.card  # lineage and lerobot's info.json summary
    assert not any(Path(u["folder_path"]).exists() for u in uploads)  # temporary folders removed
    assert all(u["revision"] == "iter1" and u["delete_patterns"] == "*" for u in uploads)
    tags = [kw["tag"] for name, _, kw in api.calls if name == "create_tag"]
    assert tags == [plans[0].tag, plans[1].tag, "v3.0"]
    assert [d["commit"] for d in done] == [
        kw["revision"] for name, _, kw in api.calls if name == "create_tag" and kw["tag"].startswith("tacodata-")]
    assert not any("token" in kw for _, _, kw in api.calls)


def test_push_failure_names_progress(chain_dir, monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)

    class Failing(RecordingApi):
        def upload_folder(self, **kwargs):
            raise OSError("connection refused")

    with pytest.raises(TacoError, match="failed after 0 of 2 versions: connection refused"):
        push(plan(chain_dir), "me/wipe", api=Failing())

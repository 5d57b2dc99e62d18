"""Pushing dataset versions to the Hugging Face Hub (through ``huggingface_hub``).

Each version becomes one commit on the branch whose tree is exactly that version (files of an
earlier version that this one lacks are deleted in the same commit), tagged
``tacodata-<lineage id>``; the last version pushed also gets lerobot's codebase tag ``v3.0``, so
``LeRobotDataset(repo_id)`` loads it. Each commit also carries the version's ``README.md``: the
dataset card a Hub user expects (lerobot's own card, with its tags and the ``info.json``
summary) plus tacodata's part: the episodes by source and outcome, and the lineage chain with
each stage's parameters. Tokens come from huggingface_hub's login or environment and are never
printed or written anywhere.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

from tacodata.errors import TacoError

CODEBASE_TAG = "v3.0"
SKIP_DIRS = {".cache", "images"}  # lerobot's temporary image staging is never uploaded


@dataclass
class VersionPlan:
    root: Path
    lineage_id: str
    stage: str
    files: list[tuple[str, int]]  # (path in repo, bytes)
    card: str = ""  # README.md of the commit

    @property
    def tag(self) -> str:
        return f"tacodata-{self.lineage_id}"

    @property
    def size(self) -> int:
        return sum(n for _, n in self.files)


def versions_in(path: Path) -> list[Path]:
    """``path`` itself if it is a dataset, else the datasets directly inside it, oldest first
    (parents before children by lineage, then by creation time)."""
    import tacodata.dataset as td

    path = Path(path)
    if td.is_dataset(path):
        return [path]
    if not path.is_dir():
        raise TacoError(f"{path}: no such directory")
    found = [p for p in sorted(path.iterdir()) if td.is_dataset(p) and not p.name.startswith(".")]
    if not found:
        raise TacoError(f"{path}: neither a dataset nor a directory of dataset versions")
    records = {p: (td.open(p).lineage or {}) for p in found}
    by_id = {r.get("id"): p for p, r in records.items() if r.get("id")}

    def depth(p: Path, seen=()) -> int:
        parents = records[p].get("parents") or []
        ids = [q.get("id") for q in parents if q.get("id") in by_id and by_id[q.get("id")] not in seen]
        return 1 + max((depth(by_id[i], (*seen, p)) for i in ids), default=0)

    return sorted(found, key=lambda p: (depth(p), records[p].get("created", "")))


def plan(path: Path) -> list[VersionPlan]:
    import tacodata.dataset as td

    out = []
    for root in versions_in(path):
        ds = td.open(root).check()
        lineage = ds.lineage
        if not lineage:
            from tacodata.dataset.lineage import content_id

            lineage = {"id": content_id(root), "stage": "external"}
        files = []
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.startswith("."))
            for name in sorted(filenames):
                p = Path(dirpath) / name
                files.append((p.relative_to(root).as_posix(), p.stat().st_size))
        card = dataset_card(ds)
        files = [(n, b) for n, b in files if n != "README.md"] + [("README.md", len(card.encode()))]
        out.append(VersionPlan(root, lineage["id"], lineage.get("stage", ""), files, card))
    return out


CARD_TAGS = ["tacodata", "tactile", "force-torque", "taco", "cfg-rl"]


def dataset_card(ds, repo_id: str | None = None) -> str:
    """lerobot's dataset card for ``ds`` plus tacodata's section (sources, outcomes, lineage)."""
    import json
    from collections import Counter

    from lerobot.datasets.utils import DatasetInfo, create_lerobot_dataset_card

    from tacodata.dataset.lineage import chain

    robot = (ds.robot or {}).get("robot")
    tags = CARD_TAGS + ([robot] if robot else [])
    card = create_lerobot_dataset_card(tags=tags, dataset_info=DatasetInfo.from_dict(ds.info), license="apache-2.0",
                                       repo_id=repo_id)
    lines = ["", "## tacodata", "",
             "Curated with [tacodata](https://github.com/tacodata/tacodata) (the data side of TACO). "
             "`meta/tacodata/` holds the episode sidecars and the lineage; the `advantage` column, where "
             "present, is the CFG-RL label y.", ""]
    side = ds.episodes_sidecar.to_pylist()
    counts = Counter((r["source"], r["outcome"]) for r in side)
    lines += ["| source | outcome | episodes |", "|---|---|---|"]
    lines += [f"| {s} | {o} | {n} |" for (s, o), n in sorted(counts.items())]
    lines += ["", "### Lineage (newest first)", ""]
    for path, rec in chain(ds.root):
        rec = rec or {"stage": f"not found: {path}"}
        params = json.dumps(rec.get("params") or {}, sort_keys=True, default=str)
        lines.append(f"- `{rec.get('id', '?')}` **{rec.get('stage', 'external')}** "
                     f"({rec.get('created', '')}): `{params}`")
    return str(card) + "\n".join(lines) + "\n"


def push(plans: list[VersionPlan], repo_id: str, *, branch: str | None = None, private: bool | None = None,
         api=None) -> list[dict]:
    """Upload each planned version as one commit and tag it; returns what was pushed."""
    if os.environ.get("HF_HUB_OFFLINE", "0").lower() in ("1", "true", "yes"):
        raise TacoError("the Hugging Face Hub is unreachable: HF_HUB_OFFLINE is set (use --dry-run to see the plan)")
    from huggingface_hub import HfApi
    from huggingface_hub.errors import HfHubHTTPError

    api = api or HfApi()
    done = []
    try:
        api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
        if branch:
            api.create_branch(repo_id, repo_type="dataset", branch=branch, exist_ok=True)
        for i, v in enumerate(plans):
            with _with_card(v) as folder:
                info = api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=str(folder),
                                         revision=branch, commit_message=f"tacodata {v.stage} {v.lineage_id}",
                                         delete_patterns="*",
                                         ignore_patterns=[f"{d}/**" for d in SKIP_DIRS] + [".*", "**/.*"])
            oid = getattr(info, "oid", None)
            api.create_tag(repo_id, repo_type="dataset", tag=v.tag, revision=oid, exist_ok=True)
            if i == len(plans) - 1:
                try:
                    api.delete_tag(repo_id, repo_type="dataset", tag=CODEBASE_TAG)
                except HfHubHTTPError:
                    pass
                api.create_tag(repo_id, repo_type="dataset", tag=CODEBASE_TAG, revision=oid)
            done.append({"version": str(v.root), "lineage_id": v.lineage_id, "commit": oid, "tag": v.tag})
    except (OSError, HfHubHTTPError) as exc:  # network down, auth, permissions
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise TacoError(f"push to {repo_id} failed after {len(done)} of {len(plans)} versions: {msg}") from None
    return done


@contextlib.contextmanager
def _with_card(v: VersionPlan):
    """A temporary folder beside the version holding its files (hard links, or copies across file
    systems) and the card, so one commit uploads both and the version itself is never touched."""
    import tempfile

    from tacodata.dataset.staging import link_file

    with tempfile.TemporaryDirectory(dir=v.root.parent, prefix=f".{v.root.name}.push-") as tmp:
        for name, _ in v.files:
            if name == "README.md":
                continue
            dst = Path(tmp) / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            link_file(v.root / name, dst)
        (Path(tmp) / "README.md").write_text(v.card)
        yield Path(tmp)

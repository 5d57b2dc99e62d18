"""``tacodata push``: dataset versions to the Hugging Face Hub, tagged with their lineage ids."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def push(
    path: Annotated[Path, typer.Argument(help="A dataset version, or a directory of versions (e.g. a run).",
                                         show_default=False)],
    repo_id: Annotated[str, typer.Option("--repo-id", help="Hub dataset repository, ORG/NAME.", show_default=False)],
    branch: Annotated[str | None, typer.Option(help="Branch to push to (created if missing; default: main).")] = None,
    private: Annotated[bool, typer.Option(help="Create the repository private.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print exactly what would be uploaded; upload "
                                                            "nothing.")] = False,
) -> None:
    """Push versions (one commit each, tagged tacodata-<lineage id>; the last also v3.0).

    Example: [bold]tacodata push tacodata-demo/iter-1/train --repo-id me/wipe-taco --dry-run[/bold]
    """
    from rich.console import Console

    from tacodata.dataset.hub import CODEBASE_TAG, plan
    from tacodata.dataset.hub import push as run

    if "/" not in repo_id or repo_id.count("/") != 1 or not all(repo_id.split("/")):
        from tacodata.errors import TacoError

        raise TacoError(f"--repo-id must be ORG/NAME, got {repo_id!r}")
    plans = plan(path)
    con = Console()
    target = f"{repo_id}@{branch or 'main'}"
    for i, v in enumerate(plans):
        tags = [v.tag] + ([CODEBASE_TAG] if i == len(plans) - 1 else [])
        con.print(f"[bold]{v.root}[/bold] → {target}  ({len(v.files)} files, {v.size / 1e6:.2f} MB; "
                  f"tags: {', '.join(tags)})")
        if dry_run:
            for name, size in v.files:
                con.print(f"  {name}  {size}", highlight=False)
            if i == len(plans) - 1:
                con.print(f"[bold]README.md[/bold] (the dataset card of {v.root.name}):", highlight=False)
                con.print(v.card, highlight=False, markup=False)
    if dry_run:
        con.print(f"dry run: nothing uploaded ({len(plans)} version(s))")
        return
    for row in run(plans, repo_id, branch=branch, private=private or None):
        con.print(f"pushed {row['version']} as {row['commit']} ({row['tag']})")


def register(app: typer.Typer) -> None:
    app.command()(push)

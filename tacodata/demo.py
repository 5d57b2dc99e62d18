"""The demo job (CONTRACT §6): data from the embedded default, then every stage that exists.

Until the simulator lands, the data are synthetic visuo-tactile episodes
(:mod:`tacodata.synthetic`).
"""

from __future__ import annotations

import time
from pathlib import Path

from tacodata.dataset.write import check_target


def run_demo(out: Path, *, quick: bool = False, seed: int = 0) -> dict:
    from collections import Counter

    from rich.console import Console
    from rich.table import Table

    from tacodata import synthetic

    con = Console(stderr=True)
    check_target(out)
    t0 = time.perf_counter()
    n_demos, n_rollouts, length = (2, 4, 30) if quick else (8, 16, 60)
    with con.status("synthesizing visuo-tactile episodes"):
        ds = synthetic.write(out / "source", n_demos, n_rollouts, length=length, seed=seed)
    side = ds.episodes_sidecar
    outcomes = Counter(zip(side["source"].to_pylist(), side["outcome"].to_pylist(), strict=True))
    summary = {
        "episodes": ds.num_episodes, "frames": ds.num_frames,
        "demos": outcomes[("demo", "success")] + outcomes[("demo", "failure")],
        "rollouts": sum(v for (s, _), v in outcomes.items() if s == "rollout"),
        "rollout_success_rate": outcomes[("rollout", "success")] / max(1, n_rollouts),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    table = Table(title=f"tacodata demo → {out}")
    table.add_column("version")
    table.add_column("what", justify="left")
    table.add_row("source", f"{ds.num_episodes} episodes ({summary['demos']} demos, {summary['rollouts']} rollouts), "
                  f"{ds.num_frames} frames; rollout success {summary['rollout_success_rate']:.0%}")
    Console().print(table)
    con.print(f"done in {summary['seconds']} s; inspect with: tacodata info {out / 'source'}")
    return summary

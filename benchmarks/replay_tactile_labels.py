"""The replay's tactile check against the commands that made a kept set and against its labels.

For every kept candidate of a ``sim``-generator run (which carries ``action.commanded``), the
largest difference (share of a channel's range, frames 1 … T − 1) between its tactile and the
pads' wrench the simulator's controller produces from the anchor's state, once for
``action.commanded`` (what the replay's check uses) and once for ``action`` (the labelling
model's estimate), with the labels' largest per-frame position error:

    uv run python benchmarks/replay_tactile_labels.py q/iter-1/kept
"""

from __future__ import annotations

import sys

import numpy as np

import tacodata.dataset as td
from tacodata.stages.replay import (
    TACTILE_TOL,
    TactilePhysics,
    anchor_sim_states,
    anchor_source,
    scene_of,
    tactile_mismatch,
    tactile_scale,
)


def main(path: str) -> None:
    kept = td.open(path)
    kept.require("observation.tactile", "action", "action.commanded")
    states = anchor_sim_states(kept)
    if states is None:
        raise SystemExit(f"{path}: the anchors' dataset has no observation.sim_state")
    scale = tactile_scale(anchor_source(kept))
    tac, lab, cmd = (kept.column(c) for c in ("observation.tactile", "action", "action.commanded"))
    physics: dict[str, TactilePhysics] = {}
    errs: dict[str, list[float]] = {"action.commanded": [], "action": []}
    try:
        for e in range(kept.num_episodes):
            task = scene_of(kept.episode_task(e), None)
            ph = physics.get(task) or physics.setdefault(task, TactilePhysics(task))
            sl = kept.episode_slice(e)
            for name, a in (("action.commanded", cmd), ("action", lab)):
                errs[name].append(tactile_mismatch(tac[sl], ph.run(states[e], a[sl]), scale)[1])
            print(f"episode {e}: labels up to {np.abs(lab[sl][:, :3] - cmd[sl][:, :3]).max() * 1000:.1f} mm off; "
                  f"tactile vs commands {errs['action.commanded'][-1]:.3g}, vs labels {errs['action'][-1]:.3g}")
    finally:
        for ph in physics.values():
            ph.close()
    for name, v in errs.items():
        v = np.array(v)
        print(f"{name}: {int((v > TACTILE_TOL).sum())} of {len(v)} mismatched at {TACTILE_TOL}; "
              f"largest difference {v.min():.3g} … {v.max():.3g} of a range")


if __name__ == "__main__":
    main(sys.argv[1])

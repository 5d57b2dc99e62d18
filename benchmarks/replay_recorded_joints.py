"""Do kept corrections touch the table at the joints the simulator recorded?

    uv run python benchmarks/replay_recorded_joints.py KEPT [--task wipe_whiteboard]

The replay (`tacodata replay`) executes the IK solution of a correction's ``action`` column, the
labelling model's actions. This script sets the arm to each frame's recorded
``observation.state`` in the anchor's restored scene instead, and lists every pad–table contact.
It separates a physics fault (contacts here too) from an action-label fault (contacts only in
the replay). docs/replay.md has the numbers it gave on `tacodata demo --quick`.
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

import tacodata.dataset as td
from tacodata.stages.replay import Replayer, anchor_sim_states

PADS = {"left_pad", "right_pad"}


def pad_table_contacts(kept, task: str) -> list[list[int]]:
    """Per episode, the frames at which a pad touches the table at the recorded joints."""
    anchors = anchor_sim_states(kept)
    if anchors is None:
        raise SystemExit("error: the anchors' dataset has no observation.sim_state")
    state = kept.column("observation.state")
    replayer, out = None, []
    for e in range(kept.num_episodes):
        q = np.asarray(state[kept.episode_slice(e)], dtype=np.float64)
        replayer = replayer or Replayer(task, sim_state=anchors[e])
        replayer.env.set_state(np.asarray(anchors[e], dtype=np.float64))
        m, d = replayer.model, replayer.data
        frames = []
        for f in range(len(q)):
            d.qpos[replayer.arm_q] = q[f, :7]
            mujoco.mj_forward(m, d)
            for c in d.contact[:d.ncon]:
                names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (c.geom1, c.geom2)}
                if "table" in names and names & PADS:
                    frames.append(f)
                    break
        out.append(frames)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kept")
    ap.add_argument("--task", default="wipe_whiteboard")
    args = ap.parse_args()
    contacts = pad_table_contacts(td.open(args.kept), args.task)
    for e, frames in enumerate(contacts):
        print(f"episode {e}: pad-table contact at recorded joints, frames {frames or 'none'}")
    print(f"{sum(bool(f) for f in contacts)} of {len(contacts)} episodes touch the table")


if __name__ == "__main__":
    main()

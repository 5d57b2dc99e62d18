"""Offline check of trained policies: predicted vs recorded first actions on a dataset's frames.

    uv run python benchmarks/policy_offline_check.py DATASET POLICY_DIR [POLICY_DIR ...]

Prints, per policy and per (label, guidance), the mean |a_pred - a| per action channel over the
first 270 frames (the same flow noise for every policy) and the gripper command around the grasp
of episode 0. A broken policy (the std-0 normalisation bug) is off by metres here; a policy that
only misbehaves in closed loop is not (RESULTS-policy.md).
"""

import sys

import numpy as np
import torch

import tacodata.dataset as td
from tacodata.policy.sim_adapter import load_policy
from tacodata.policy.training import FrameBank


def main(dataset: str, policies: list[str], frames: int = 270) -> None:
    torch.set_num_threads(1)
    ds = td.open(dataset)
    np.set_printoptions(precision=4, suppress=True, linewidth=200)
    for path in policies:
        pol, pre, post = load_policy(path)
        cfg = pol.config
        bank = FrameBank(ds, cfg.image_size, cfg.chunk_size, cfg.tactile_history, False)
        idx = torch.arange(0, min(ds.num_frames, frames))
        obs, extra = bank.batch(idx)
        true = obs["action"][:, 0].numpy()
        batch = pre({k: v for k, v in obs.items() if k not in ("action", "action_is_pad")})
        batch["frame_fraction"] = extra["frame_fraction"]
        noise = torch.randn(len(idx), cfg.chunk_size, 7, generator=torch.Generator().manual_seed(0))
        for label, w in ((1, None), (1, 1.0), (None, 1.0)):
            if not cfg.use_advantage and label is None:
                continue
            a = post(pol.predict_action_chunk(batch, noise=noise, label=label, guidance=w))[:, 0].numpy()
            print(path, "label", label, "w", w, "MAE", np.abs(a - true).mean(0),
                  "gripper pred/true at frames 14-18 of episode 0:", a[14:19, 6].round(2), true[14:19, 6])
        print("  config: advantage", cfg.use_advantage, "w", cfg.guidance, "frozen trunk", cfg.freeze_trunk,
              "tactile dropout", cfg.tactile_dropout)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])

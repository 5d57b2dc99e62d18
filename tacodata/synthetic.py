"""Small synthetic visuo-tactile episodes, for the demo and the tests.

Not a simulator: a two-subtask "press and slide" story told in arrays. A grey square (the
gripper) moves to a target and presses; the two fingertip sensors see the normal force rise at
contact. Demonstrations press firmly; failed rollouts press too lightly from a failure onset
on, so the failure shows in the tactile channels more than in the image. Keyframes, outcome and
failure onset are known by construction and stored in the episodes sidecar.
"""

from __future__ import annotations

import numpy as np

import tacodata.dataset as td

TACTILE_NAMES = [f"{side}.{axis}" for side in ("left", "right")
                 for axis in ("fx", "fy", "fz", "tx", "ty", "tz")]
CAMERA = "observation.images.front"
ROBOT_JSON = {"robot": "fr3", "action_space": "delta_ee", "rotation": "euler_xyz", "frame": "base"}
FR3_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def features(size: int) -> dict:
    """The features of a tacodata dataset (CONTRACT §2) with one front camera of ``size`` px."""
    return {
        CAMERA: {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"]},
        "observation.tactile": {"dtype": "float32", "shape": [12], "names": TACTILE_NAMES},
        "observation.state": {"dtype": "float32", "shape": [8],
                              "names": [f"joint{i}" for i in range(1, 8)] + ["gripper"]},
        "action": {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "rx", "ry", "rz", "gripper"]},
    }


def episode(rng: np.random.Generator, length: int, size: int, *, fail: bool) -> tuple[dict, dict]:
    """(columns, sidecar fields) of one episode."""
    t = np.arange(length)
    k1 = int(length * rng.uniform(0.3, 0.4))            # grasp/contact done
    k2 = int(length * rng.uniform(0.75, 0.85))          # slide done
    onset = int(rng.integers(k1 + 2, max(k1 + 3, k2 - 2))) if fail else -1
    # End-effector path in the image plane: approach, then slide.
    x = np.interp(t, [0, k1, k2, length - 1], [0.2, 0.4, 0.8, 0.8]) + rng.normal(0, 0.003, length)
    y = np.interp(t, [0, k1, length - 1], [0.2, 0.6, 0.6]) + rng.normal(0, 0.003, length)
    press = np.clip((t - k1 + 3) / 3.0, 0, 1) * (t < k2 + 2)
    force = 8.0 * press
    if fail:
        force[onset:] *= rng.uniform(0.1, 0.3)          # too little pressure from the onset on
    frames = np.full((length, size, size, 3), 235, dtype=np.uint8)
    frames[:, int(size * 0.55):int(size * 0.65), int(size * 0.35):int(size * 0.9)] = (40, 90, 200)  # the mark
    half = max(2, size // 12)
    for i in range(length):
        cx, cy = int(x[i] * size), int(y[i] * size)
        shade = 60 if press[i] > 0.5 else 110
        frames[i, max(0, cy - half):cy + half, max(0, cx - half):cx + half] = shade
    noise = rng.normal(0, 0.05, (length, 12))
    tactile = noise
    tactile[:, 2] += force + 0.3 * rng.normal(size=length)       # left fz
    tactile[:, 8] += force + 0.3 * rng.normal(size=length)       # right fz
    tactile[:, 0] += 0.15 * force * np.gradient(x) * 50          # friction while sliding
    tactile[:, 6] -= 0.15 * force * np.gradient(x) * 50
    q = FR3_HOME + 0.2 * np.stack([np.sin(x * (j + 1)) * (y - 0.2) for j in range(7)], axis=1)
    grip = np.where(t >= k1, 0.0, 0.04)[:, None]
    state = np.concatenate([q, grip], axis=1)
    action = np.zeros((length, 7))
    action[:-1, 0] = np.diff(x) * 0.3
    action[:-1, 1] = np.diff(y) * 0.3
    action[:, 2] = -0.002 * press
    action[:, 6] = (t >= k1 - 1).astype(float)
    columns = {
        CAMERA: frames,
        "observation.tactile": tactile.astype(np.float32),
        "observation.state": state.astype(np.float32),
        "action": action.astype(np.float32),
    }
    side = {"outcome": "failure" if fail else "success", "failure_onset": onset,
            "keyframes": [k1] if fail else [k1, k2]}
    return columns, side


def episodes(n_demos: int, n_rollouts: int, *, length: int = 40, size: int = 48, seed: int = 0,
             fail_rate: float = 0.6, task: str = "press and slide the eraser across the mark"):
    """Yield (columns, task, sidecar) for demos then rollouts (a share ``fail_rate`` failing)."""
    rng = np.random.default_rng(seed)
    n_fail = int(round(n_rollouts * fail_rate))
    fails = [False] * n_demos + list(rng.permutation([True] * n_fail + [False] * (n_rollouts - n_fail)))
    for i, fail in enumerate(fails):
        columns, side = episode(rng, length, size, fail=bool(fail))
        side["source"] = "demo" if i < n_demos else "rollout"
        yield columns, task, side


def write(out, n_demos: int = 4, n_rollouts: int = 6, *, length: int = 40, size: int = 48, seed: int = 0):
    """A synthetic dataset written through tacodata's own writer."""

    eps = [td.Episode(cols, task, side) for cols, task, side in
           episodes(n_demos, n_rollouts, length=length, size=size, seed=seed)]
    return td.append_episodes(None, eps, out, stage="synthetic", fps=10, features=features(size),
                              robot_type="fr3", params={"demos": n_demos, "rollouts": n_rollouts,
                                                        "length": length, "size": size, "seed": seed},
                              sidecars={"robot.json": ROBOT_JSON})

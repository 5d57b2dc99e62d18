"""A trained ``taco`` policy behind the simulator's ``SimPolicy`` interface (``reset``, ``act``).

    policy = load_sim_policy("runs/wipe/pi1")          # seed: the flow's noise, drawn anew per episode
    tacodata.sim.deploy.evaluate("wipe_whiteboard", policy, episodes=30, seed=1000)

The adapter runs lerobot's own loop (CONTRACT of ``notes/policy.md``): preprocessor →
``select_action`` → postprocessor. The tactile history and the action-chunk queue live in the
policy and are cleared by ``reset()``; the frame fraction comes from the observation's
``frame_index`` / ``episode_length``.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np

from tacodata.errors import TacoError


def load_policy(path, *, device: str = "cpu"):
    """(policy, preprocessor, postprocessor) of a trained ``taco`` directory, in eval mode."""
    path = Path(path)
    cfg_file = path / "config.json"
    if not cfg_file.is_file() or not (path / "model.safetensors").is_file():
        raise TacoError(f"{path}: not a trained policy directory (config.json and model.safetensors needed)")
    try:
        kind = json.loads(cfg_file.read_text()).get("type")
    except json.JSONDecodeError as exc:
        raise TacoError(f"{cfg_file}: not JSON ({exc})") from None
    if kind != "taco":
        raise TacoError(f"{path}: a {kind!r} policy; tacodata deploys 'taco' policies")
    from lerobot.policies.factory import make_pre_post_processors

    from tacodata.policy.configuration_taco import load_config
    from tacodata.policy.modeling_taco import TacoPolicy
    from tacodata.policy.processor_taco import with_press_step

    cfg = load_config(path)
    cfg.device = device
    with contextlib.redirect_stdout(io.StringIO()):   # lerobot prints "Loading weights ..." to stdout
        policy = TacoPolicy.from_pretrained(path, config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path),
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return policy, with_press_step(pre), post


class SimPolicyAdapter:
    """``reset()`` / ``act(obs) -> (A,) float32`` for ``tacodata.sim.deploy``."""

    def __init__(self, policy, pre, post, *, seed: int = 0, guidance: float | None = None, path=None):
        import torch

        self.policy, self.pre, self.post = policy, pre, post
        self.path = None if path is None else str(path)       # deploy records it as the policy's name
        self.name = f"taco:{self.path}" if self.path else "taco"
        self.seed = int(seed)
        self.guidance = guidance
        self._torch = torch
        self.episode, self._acted = -1, False
        # (H, W) of the camera images the policy was trained on (None without a camera), read once:
        # act() checks every image against it. A CNN with a spatial softmax runs on any size, so a
        # mismatch would not fail by itself: it would only score worse.
        cams = [policy.config.input_features[k].shape for k in policy.camera_keys]
        self.image_size = (int(cams[0][-2]), int(cams[0][-1])) if cams else None
        self.reset()

    @property
    def config(self):
        return self.policy.config

    def deploy_size(self, size: int | None) -> int:
        """The square camera size to simulate for this policy: its training images' when ``size``
        is None, else ``size``, which must match them (the simulator's 96 for a policy without
        a camera)."""
        trained = self.image_size
        if trained is None:
            return 96 if size is None else size
        if size is None:
            return trained[0]
        if (size, size) != trained:
            raise TacoError(f"policy {self.path}: trained on {trained[0]}×{trained[1]} px images; "
                            f"--size {size} would feed it {size}×{size} (leave --size out to use {trained[0]})")
        return size

    def reset(self) -> None:
        """New episode: empty tactile history and action queue, and the flow's noise for episode
        i seeded by ``SeedSequence([seed, i])``: reproducible for a seed, and independent of what
        the episodes before it did. Episodes are counted from 0 at construction; a reset with no
        action since the last one starts no new episode (deploy resets before each episode).

        Every episode used to start the same noise sequence. An evaluation then measured one
        draw of the noise, not the policy: on the same 40 held-out scenes one π₀ succeeded 0.775,
        0.25, 0.15 and 0.45 with noise seeds 0, 1000, 1 and 2 (benchmarks/RESULTS-policy.md,
        session 9), and the loop's rollouts (noise seed 1000 + ...) differed from its evaluation
        (noise seed 0) for that reason alone."""
        self.policy.reset()
        if self._acted or self.episode < 0:
            self.episode, self._acted = self.episode + 1, False
        state = np.random.SeedSequence([self.seed, self.episode]).generate_state(2, np.uint32)
        self.policy.generator = self._torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))

    def act(self, obs: dict) -> np.ndarray:
        self._acted = True
        torch = self._torch
        cfg = self.policy.config
        batch = {}
        for key in self.policy.camera_keys:
            if key not in obs:
                raise TacoError(f"policy: the observation has no {key!r}")
            img = np.asarray(obs[key])
            if img.ndim != 3 or img.shape[-1] != 3:
                raise TacoError(f"policy: {key} must be (H, W, 3) uint8, got shape {img.shape}")
            if self.image_size is not None and img.shape[:2] != self.image_size:
                raise TacoError(f"policy: {key} is {img.shape[0]}×{img.shape[1]} px; the policy was trained on "
                                f"{self.image_size[0]}×{self.image_size[1]}")
            batch[key] = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float().div_(255.0)
        batch["observation.state"] = torch.as_tensor(np.asarray(obs["observation.state"], np.float32))[None]
        if cfg.use_tactile:
            batch["observation.tactile"] = torch.as_tensor(np.asarray(obs["observation.tactile"], np.float32))[None]
        if "task" in obs:
            batch["task"] = [obs["task"]]
        batch = self.pre(batch)
        if cfg.use_time and "frame_index" in obs and "episode_length" in obs:
            batch["frame_fraction"] = torch.tensor([obs["frame_index"] / max(int(obs["episode_length"]), 1)])
        kwargs = {} if self.guidance is None else {"guidance": self.guidance}
        action = self.policy.select_action(batch, **kwargs)
        action = self.post(action)
        return action[0].detach().cpu().numpy().astype(np.float32)


def load_sim_policy(path, *, seed: int = 0, guidance: float | None = None, contact_steps: int | None = None,
                    device: str = "cpu") -> SimPolicyAdapter:
    """A trained policy directory as a ``SimPolicy``. ``guidance`` overrides the trained w;
    ``contact_steps`` the trained ``contact_action_steps`` (0: no re-planning in contact)."""
    if guidance is not None and (not np.isfinite(guidance) or guidance < 1.0):
        raise TacoError(f"policy: guidance must be >= 1, got {guidance}")
    policy, pre, post = load_policy(path, device=device)
    if contact_steps is not None:
        if contact_steps < 0:
            raise TacoError(f"policy: contact steps must be >= 0 (0: off), got {contact_steps}")
        policy.config.contact_action_steps = int(contact_steps) or None
        try:
            policy.config.__post_init__()
        except ValueError as exc:
            raise TacoError(f"policy {path}: {exc}") from None
    return SimPolicyAdapter(policy, pre, post, seed=seed, guidance=guidance, path=path)

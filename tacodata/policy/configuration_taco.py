"""The ``taco`` policy's configuration, registered with lerobot's config registry.

Importing this module registers the type name ``taco``; lerobot finds the model in the sibling
``modeling_taco`` and the processors in ``processor_taco`` by its naming convention
(``policies/factory.py``), so ``lerobot-train --policy.type=taco
--policy.discover_packages_path=tacodata.policy`` trains it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

STATE_KEY = "observation.state"
TACTILE_KEY = "observation.tactile"
LABEL_KEY = "advantage"
# The fingertips' press (N), added by the taco preprocessor from the raw tactile before normalisation
# (``processor_taco.TactilePressStep``): what ``contact_action_steps`` decides by.
PRESS_KEY = "observation.press"


def load_config(path) -> TacoConfig:
    """A trained policy directory's config. A config saved before ``tactile_clip`` existed loads
    with the clip off, so that policy acts (and warm-starts) as it was trained."""
    import json
    from pathlib import Path

    cfg = PreTrainedConfig.from_pretrained(path)
    if "tactile_clip" not in json.loads((Path(path) / "config.json").read_text()):
        cfg.tactile_clip = None
    return cfg


@PreTrainedConfig.register_subclass("taco")
@dataclass
class TacoConfig(PreTrainedConfig):
    """CFG-RL policy of the paper's §3.3 at CPU scale.

    A small CNN with spatial softmax (the image "trunk", frozen after a warm start) and the state
    give the prefix z; a flow-matching action expert predicts a chunk of ``chunk_size`` actions,
    conditioned through adaRMSNorm on c = c_sigma + lambda_f c_f + lambda_y c_y(y~).
    """

    # Inputs and outputs.
    chunk_size: int = 8                 # actions predicted per chunk
    n_action_steps: int = 4             # of which this many are executed before re-planning
    # Re-planning in contact (inference only): while the fingertips press, the chunk is re-planned
    # after at most ``contact_action_steps`` actions instead of ``n_action_steps``; None: off. The
    # press is the two pads' force along the finger (tactile channels left.fx + right.fx, N, before
    # normalisation), in contact above ``contact_force``. Why: a 4-action open-loop chunk cannot
    # follow the force, and re-planning every action everywhere breaks the grasp (narrow board:
    # π₀ 0.398 as trained, 0.007 re-planning every action, 0.440 re-planning every action only in
    # contact; RESULTS-policy.md, session 34).
    contact_action_steps: int | None = None
    contact_force: float = 3.0
    tactile_history: int = 8            # tactile frames (current and the 7 before) behind c_f
    image_size: int = 64                # images are resized to this before the CNN
    use_tactile: bool = True            # False: c_f is left out (lambda_f = 0)
    use_advantage: bool = True          # False: plain BC on the same data (no label, no guidance)
    # The frame fraction t / episode length as an input. Off by default: with it, π₀ on a few demos
    # learns to close the gripper on the clock, and post-training data whose approach is slower or
    # faster than the demos' (rollouts, corrections) made it close in mid-air (measured:
    # RESULTS-policy.md, "The clock").
    use_time: bool = False
    episode_length: int = 45            # for the frame fraction when the caller gives none

    # CFG-RL.
    guidance: float = 1.5               # w in u = u_null + w (u_1 - u_null)
    label_dropout: float = 0.1          # p_drop: y is replaced by the learned null label
    lambda_f: float = 1.0
    # Tactile regularisation (training only). With a few near-identical demos the 96-number tactile
    # history is a perfect phase code, and a policy that reads it as one fails once deployment
    # forces differ a little from the demos' (measured: docs/policy.md). ``tactile_dropout``: the
    # probability that a sample's c_f is left out; ``tactile_noise``: the std of Gaussian noise on
    # the normalised tactile history.
    tactile_dropout: float = 0.5
    tactile_noise: float = 0.3
    # The normalised tactile input is clipped to [-tactile_clip, tactile_clip] (training and
    # inference; None: not clipped). Why: the statistics come from a few demos, whose torques and
    # shear are near zero (std at the 1e-2 floor), so a jam's forces reached the encoder at 30–80
    # standard deviations and π₀ commanded the hand open and dropped the peg on 36 of 40 held-out
    # insert_grip_hold scenes; clipped at 3 at inference alone, the same π₀ dropped none
    # (RESULTS-policy.md, session 19).
    tactile_clip: float | None = 3.0
    lambda_y: float = 1.0
    # The advantage labels (0, 1) some training run of this policy has seen. A label no run has
    # seen is saved as a copy of the learned null label (``TacoPolicy.settle_unseen_labels``), so
    # the first post-training on y = 0 starts from the unconditional policy instead of a random
    # embedding as large as c_sigma (RESULTS-policy.md, session 5).
    labels_trained: list[int] = field(default_factory=list)
    flow_steps: int = 10                # Euler steps from sigma = 1 to 0
    # The std of the noise the flow starts from at inference (1: sample the trained distribution;
    # below 1: nearer its mode, 0: deterministic). Why: the approach of a policy that does not see
    # the eraser is open loop, so the spread of each sampled action is a random walk of the grasp
    # point (RESULTS-policy.md, session 10). Training is unchanged.
    noise_scale: float = 1.0
    # The noise std while the fingertips press (the press above ``contact_force``, as for
    # ``contact_action_steps``), at the chunks sampled then; None: ``noise_scale`` everywhere. Tried
    # because at noise 0.5 π₀ keeps nearly every grasp but presses too hard; measured, it does not
    # help: with 0.5 before contact and 1 in contact the press stays too hard (narrow board, π₀
    # re-planning in contact: 0.180 against 0.440 at 1 everywhere; RESULTS-policy.md, session 35).
    contact_noise_scale: float | None = None
    # Training: the flow loss on the z action (the press axis) of samples whose press is above
    # ``contact_force`` is weighted by this (1: every entry alike). Why: the servo expert's answer to
    # the press is a tenth of a standard deviation of the normalised z action, and no policy trained
    # with weight 1 servoes (its z moves under 0.05 mm per N of press against the expert's 0.40;
    # policy_probe.py servo, RESULTS-policy.md, session 36).
    contact_z_weight: float = 1.0
    # The tactile features c_f also go into the action expert's input, beside the noisy chunk and
    # the prefix (off: c_f only conditions the adaRMSNorm layers, the paper's c). Why: with c_f as a
    # condition alone no policy servoes on force (RESULTS-policy.md, session 36).
    tactile_to_expert: bool = False

    # Knowledge insulation: the image trunk (CNN, spatial softmax, prefix MLP) gets no updates.
    freeze_trunk: bool = False
    augment_shift: int = 4              # random image shift (px at image_size) in training

    # Sizes.
    cnn_channels: list[int] = field(default_factory=lambda: [16, 32, 32, 32])
    prefix_dim: int = 128
    cond_dim: int = 128
    expert_dim: int = 128
    expert_blocks: int = 3

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 10.0
    # Cosine decay of the learning rate from optimizer_lr to optimizer_decay_lr over
    # scheduler_decay_steps (lerobot's cosine_decay_with_warmup, without warmup); None: constant.
    # train_policy sets scheduler_decay_steps to its own steps; a warm start (post-training) runs at
    # a constant training.POST_LR, the rate this decay ends at. The warm start on six demos with a
    # constant 1e-3 was not converged: with the decay π₀ scores 0.386 against 0.233 (task score
    # 0.508 against 0.368), 4 data seeds x 200 held-out episodes (RESULTS-policy.md, session 7).
    optimizer_decay_lr: float | None = 1e-4
    scheduler_decay_steps: int = 30000
    # An exponential moving average of the weights (``TacoPolicy.update``, which lerobot-train calls
    # after every optimiser step), saved in place of the last iterate: decay 1 - (1 + step)^-ema_power,
    # capped at ema_max_decay, counted from the run's start (a warm start's average starts at its
    # init). None: the last iterate is saved.
    ema_power: float | None = None
    ema_max_decay: float = 0.9999
    # The label embedding c_y's own learning rate (its own AdamW group); None: optimizer_lr. Why: π₀
    # never sees y = 0, so post-training starts c_y(0) as the null label's copy, and at POST_LR it
    # barely leaves it (RESULTS-policy.md, session 22).
    label_lr: float | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.n_action_steps < 1 or self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps must be in [1, chunk_size={self.chunk_size}], got {self.n_action_steps}")
        if self.contact_action_steps is not None:
            k = self.contact_action_steps
            if isinstance(k, bool) or not isinstance(k, int | float) or k != int(k):
                raise ValueError(f"contact_action_steps must be a whole number of actions (or null: off), got {k!r}")
            self.contact_action_steps = int(k)   # saved as an int: config.json's decoder refuses 1.0
            if not 1 <= self.contact_action_steps <= self.n_action_steps:
                raise ValueError(f"contact_action_steps must be in [1, n_action_steps={self.n_action_steps}] "
                                 f"(or null: off), got {self.contact_action_steps}")
        if not (math.isfinite(self.contact_force) and self.contact_force >= 0):
            raise ValueError(f"contact_force must be a number of N >= 0, got {self.contact_force}")
        if self.tactile_history < 1:
            raise ValueError(f"tactile_history must be >= 1, got {self.tactile_history}")
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {self.flow_steps}")
        if not 0 <= self.tactile_dropout <= 1:
            raise ValueError(f"tactile_dropout must be in [0, 1], got {self.tactile_dropout}")
        if self.tactile_clip is not None and not self.tactile_clip > 0:
            raise ValueError(f"tactile_clip must be > 0 or None, got {self.tactile_clip}")
        if self.tactile_noise < 0:
            raise ValueError(f"tactile_noise must be >= 0, got {self.tactile_noise}")
        if not (math.isfinite(self.noise_scale) and self.noise_scale >= 0):
            raise ValueError(f"noise_scale must be a number >= 0, got {self.noise_scale}")
        if self.contact_noise_scale is not None:
            if not (math.isfinite(self.contact_noise_scale) and self.contact_noise_scale >= 0):
                raise ValueError(f"contact_noise_scale must be a number >= 0 (or null), got {self.contact_noise_scale}")
        if isinstance(self.contact_z_weight, bool) or not (
                isinstance(self.contact_z_weight, int | float) and math.isfinite(self.contact_z_weight)
                and self.contact_z_weight > 0):
            raise ValueError(f"contact_z_weight must be a number > 0, got {self.contact_z_weight!r}")
        self.contact_z_weight = float(self.contact_z_weight)   # saved as a float (a K=V option may give 10)
        contact = [n for n in ("contact_action_steps", "contact_noise_scale") if getattr(self, n) is not None]
        if self.contact_z_weight != 1.0:
            contact.append("contact_z_weight")
        if self.tactile_to_expert:
            contact.append("tactile_to_expert")
        if contact and not self.use_tactile:
            raise ValueError(f"{', '.join(contact)} need the fingertips' tactile input: use_tactile is needed")
        if not 0 <= self.label_dropout < 1:
            raise ValueError(f"label_dropout must be in [0, 1), got {self.label_dropout}")
        if len(self.cnn_channels) != 4:
            raise ValueError("cnn_channels must list 4 layers")
        self.cnn_channels = [int(c) for c in self.cnn_channels]
        if self.optimizer_decay_lr is not None and not 0 < self.optimizer_decay_lr <= self.optimizer_lr:
            raise ValueError(f"optimizer_decay_lr must be in (0, optimizer_lr={self.optimizer_lr}], "
                             f"got {self.optimizer_decay_lr}")
        if self.scheduler_decay_steps < 1:
            raise ValueError(f"scheduler_decay_steps must be >= 1, got {self.scheduler_decay_steps}")
        if self.ema_power is not None and not self.ema_power > 0:
            raise ValueError(f"ema_power must be > 0 (or null: no average), got {self.ema_power}")
        if not 0 <= self.ema_max_decay < 1:
            raise ValueError(f"ema_max_decay must be in [0, 1), got {self.ema_max_decay}")
        if self.label_lr is not None and not self.label_lr > 0:
            raise ValueError(f"label_lr must be > 0 (or null: optimizer_lr), got {self.label_lr}")

    # ---- lerobot's hooks ---------------------------------------------------------------------
    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay,
                           grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig | None:
        if self.optimizer_decay_lr is None:
            return None
        return CosineDecayWithWarmupSchedulerConfig(num_warmup_steps=0, num_decay_steps=self.scheduler_decay_steps,
                                                    peak_lr=self.optimizer_lr, decay_lr=self.optimizer_decay_lr)

    def validate_features(self) -> None:
        """Keep only the inputs the model reads (cameras, state, tactile): lerobot infers every
        ``observation.*`` column as an input, ``observation.sim_state`` included."""
        if not self.input_features:
            raise ValueError("taco: no input features (give a dataset or input_features)")
        keep = {k: ft for k, ft in self.input_features.items()
                if ft.type is FeatureType.VISUAL or k in (STATE_KEY, TACTILE_KEY)}
        if not any(ft.type is FeatureType.VISUAL for ft in keep.values()):
            raise ValueError("taco: the policy needs at least one camera among the inputs")
        if STATE_KEY not in keep:
            raise ValueError(f"taco: the policy needs {STATE_KEY!r} among the inputs")
        if self.use_tactile and TACTILE_KEY not in keep:
            raise ValueError(f"taco: use_tactile needs {TACTILE_KEY!r} among the inputs "
                             "(or set use_tactile=false)")
        self.input_features = keep
        if not self.output_features or "action" not in self.output_features:
            raise ValueError("taco: the policy needs an 'action' output feature")

    @property
    def observation_delta_indices(self) -> list[int] | None:
        # lerobot applies one window to every observation key; the model keeps the last frame of
        # images and state and the whole window of tactile.
        if self.use_tactile and self.tactile_history > 1:
            return list(range(1 - self.tactile_history, 1))
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

"""Pre/post processors of the ``taco`` policy, found by lerobot's ``make_pre_post_processors``
through its naming convention (``processor_<type>.make_<type>_pre_post_processors``).

The pipelines: rename → batch → device → press → normalise (state, tactile and actions by
mean/std; images stay in [0, 1]) and unnormalise → cpu. The press step adds ``observation.press``,
the fingertips' press in N from the raw tactile, which ``contact_action_steps`` decides by (the
policy only sees normalised tactile). They do not carry the ``advantage`` column (lerobot's
``batch_to_transition`` drops it before any step runs); the policy looks the label up by the
``index`` key that does pass (see ``TacoPolicy._tables_from``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.processor import ObservationProcessorStep, PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.processor.normalize_processor import NormalizerProcessorStep

from tacodata.policy.configuration_taco import PRESS_KEY, TACTILE_KEY, TacoConfig

# left.fx and right.fx of the 12-D tactile layout (docs/contract.md): each pad's force along the finger
PRESS_CHANNELS = (0, 6)


@dataclass
class TactilePressStep(ObservationProcessorStep):
    """Adds ``observation.press`` (B,): left.fx + right.fx of the latest tactile frame, in N.

    It runs before the normaliser, so the policy's contact test is in newtons whatever the
    training data's statistics. Without tactile in the observation it adds nothing. Not in the
    registry: the saved pipeline names it by its import path, which loads it. The sum is
    ``tacodata.sim.normal_force``'s, written again here because importing ``tacodata.sim`` loads
    MuJoCo, which a policy trained or deployed off the simulator (lerobot-train, a robot) has no use for."""

    def observation(self, observation: dict) -> dict:
        t = observation.get(TACTILE_KEY)
        if t is None:
            return observation
        t = torch.as_tensor(t)
        last = t[:, -1] if t.ndim == 3 else t          # (B, T, 12) windows in training, (B, 12) acting
        observation[PRESS_KEY] = last[..., PRESS_CHANNELS[0]] + last[..., PRESS_CHANNELS[1]]
        return observation

    def transform_features(self, features):
        return features                                # a signal for the policy's re-planning, not a model input


def with_press_step(pre: PolicyProcessorPipeline) -> PolicyProcessorPipeline:
    """``pre`` with the press step before its normaliser, if it has none: a policy saved before the
    step existed acts as it did, and can re-plan in contact (``contact_action_steps``)."""
    if any(isinstance(s, TactilePressStep) for s in pre.steps):
        return pre
    at = next((i for i, s in enumerate(pre.steps) if isinstance(s, NormalizerProcessorStep)), len(pre.steps))
    pre.steps = [*pre.steps[:at], TactilePressStep(), *pre.steps[at:]]
    return pre


def make_taco_pre_post_processors(
    config: TacoConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
           PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    s = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, TactilePressStep(), s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )

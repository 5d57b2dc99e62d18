"""Pre/post processors of the ``taco`` policy, found by lerobot's ``make_pre_post_processors``
through its naming convention (``processor_<type>.make_<type>_pre_post_processors``).

The standard pipelines: rename → batch → device → normalise (state, tactile and actions by
mean/std; images stay in [0, 1]) and unnormalise → cpu. They do not carry the ``advantage``
column (lerobot's ``batch_to_transition`` drops it before any step runs); the policy looks the
label up by the ``index`` key that does pass (see ``TacoPolicy._tables_from``).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from tacodata.policy.configuration_taco import TacoConfig


def make_taco_pre_post_processors(
    config: TacoConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
           PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    return make_default_pre_post_processors(config, dataset_stats)

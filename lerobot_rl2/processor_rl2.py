"""``make_rl2_pre_post_processors``: the pipeline around :class:`~lerobot_rl2.modeling_rl2.RL2Policy`.

It is deliberately pass-through — rename, add batch dim, move to device, and IDENTITY (un)normalizer
steps — because RL2Policy runs the frozen base's *own* saved processors inside itself (tokenizer per
prompt, the base's normalization stats). The steps keep LeRobot's registry names
(``rename_observations_processor``, ``normalizer_processor``, ``unnormalizer_processor``,
``device_processor``) so ``lerobot-train`` / ``lerobot-eval`` overrides find them, and an override of
normalizer stats by ``lerobot-train`` has no effect on what the base sees.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_rl2.configuration_rl2 import RL2Config


def make_rl2_pre_post_processors(
    config: RL2Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    """Pass-through pre/post-processors for rl2 (``dataset_stats`` are kept but unused by IDENTITY modes)."""
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps = [steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize]
    output_steps = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)

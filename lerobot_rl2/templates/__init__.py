"""The model card an rl2 checkpoint is pushed with."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def rl2_model_card(
    policy: Any,
    dataset_repo_id: str,
    model_type: str,
    license: str | None,
    tags: list[str] | None,
    cfg: Any = None,
    dataset_meta: Any = None,
) -> Any:
    """The model card of an rl2 policy's pushed heads (``rl2_modelcard.md``): base reference, dataset, algorithm,
    hyperparameters, how to run."""
    from dataclasses import asdict
    from importlib.resources import files

    from huggingface_hub import ModelCard, ModelCardData

    base = str(policy.config.base_policy_path)
    is_hub_id = not Path(base).exists() and base.count("/") == 1
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "rl2", policy.config.steering.algo}),
        model_name="rl2",
        datasets=dataset_repo_id,
        base_model=base if is_hub_id else None,
    )
    template = files(__name__).joinpath("rl2_modelcard.md").read_text(encoding="utf-8")
    return ModelCard.from_template(
        card_data,
        template_str=template,
        base_policy_path=base,
        base_policy_revision=policy.config.base_policy_revision or "unpinned",
        base_type=policy.vla.kind,
        dataset_repo_id=dataset_repo_id,
        algo=policy.config.steering.algo,
        steering=asdict(policy.config.steering),
        latent=asdict(policy.config.latent),
        latent_dim=policy.steering.obs_dim,
        repo_id=policy.config.repo_id or "<repo id>",
        steps=getattr(cfg, "steps", None),
        batch_size=getattr(cfg, "batch_size", None),
    )

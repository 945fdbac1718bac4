"""The steering head's training batch (:class:`~lerobot_rl2.heads.networks.SteeringBatch`) from a lerobot-train batch:
the latents, the action block the head covers in the base's normalized space, and the chunked-TD targets — read from
the rl2.* columns ``rl2-extract-latents`` wrote, or computed on the fly by the frozen base
(``--policy.latent_source=base``: the same quantities from frames t and t+H)."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.utils.constants import ACTION
from torch import Tensor

from lerobot_rl2.configuration_rl2 import RL2Config
from lerobot_rl2.data.extraction import CHUNK_REWARD, LATENT, NEXT_LATENT, NEXT_MASK, RL2_PREFIX, chunked_td, td_table
from lerobot_rl2.heads.networks import SteeringBatch

LATENT_COLUMNS = (LATENT, NEXT_LATENT, CHUNK_REWARD, NEXT_MASK)


class SteeringBatches:
    """Builds the head's batches for one policy (``vla``: its :class:`~lerobot_rl2.bases.vla.FrozenVLA`)."""

    def __init__(self, config: RL2Config, vla: Any):
        self.config = config
        self.vla = vla
        self._td_cache: tuple[Any, Any, Any] | None = None  # per frame of the training dataset, built once

    def __call__(self, batch: dict[str, Any], device: torch.device) -> SteeringBatch:
        """Latents, normalized action chunk and chunked-TD targets for a training batch."""
        if self.config.latent_source == "dataset":
            missing = [k for k in LATENT_COLUMNS if k not in batch]
            if missing:
                raise KeyError(f"batch lacks {missing}: run rl2-extract-latents, or use --policy.latent_source=base")
            return SteeringBatch(
                obs=batch[LATENT].float(), actions=self.head_actions(batch),
                chunk_reward=batch[CHUNK_REWARD].float().reshape(-1), next_obs=batch[NEXT_LATENT].float(),
                next_mask=batch[NEXT_MASK].float().reshape(-1), valid=self.chunk_valid(batch, device),
            )  # fmt: skip
        return self.on_the_fly(batch, device)

    def head_actions(self, batch: dict[str, Any]) -> Tensor:
        """The dataset's action chunk in the base's normalized space, first H steps x A dims, flattened."""
        actions = self.vla.normalized_actions(batch)
        if actions.dim() == 2:
            raise ValueError("rl2 training needs action chunks: the dataset must provide action delta indices")
        sc = self.config.steering
        return actions[:, : sc.horizon, : sc.action_dims].reshape(actions.shape[0], -1).float()

    def chunk_valid(self, batch: dict[str, Any], device: torch.device) -> Tensor | None:
        """1 where the head's H actions all lie inside the episode: LeRobot pads an action chunk that runs past the
        episode's end with its last action and flags it in ``action_is_pad``; QAM leaves such chunks out of its
        critic and BC losses (``valid[..., -1]``). None when the batch has no pad flags."""
        pad = batch.get(f"{ACTION}_is_pad")
        if pad is None:
            return None
        return (~pad[:, self.config.steering.horizon - 1].bool()).float().to(device)

    def on_the_fly(self, batch: dict[str, Any], device: torch.device) -> SteeringBatch:
        """Same quantities as rl2-extract-latents writes, from frames t and t+H (observation delta indices)."""
        sc = self.config.steering
        meta = getattr(self.config, "_runtime_dataset_meta", None)
        if meta is None:
            raise RuntimeError("--policy.latent_source=base needs the dataset metadata (train with lerobot-train)")
        obs_keys = [
            k
            for k in batch
            if k.startswith("observation.") and not k.endswith("_is_pad") and not k.startswith(RL2_PREFIX)
        ]
        now = {k: (batch[k][:, 0] if k in obs_keys else v) for k, v in batch.items()}
        nxt = {k: batch[k][:, 1] for k in obs_keys}
        nxt["task"] = batch["task"]
        index = batch["index"].long().reshape(-1)
        if self._td_cache is None:
            self._td_cache = td_table(meta)
        reward, done, ends = self._td_cache
        chunk_reward, next_mask, next_index = chunked_td(reward, done, ends, index.numpy(), sc.horizon, sc.discount)
        extractor = self.vla.extractor
        obs, _ = extractor({k: v for k, v in now.items() if k in obs_keys or k == "task"}, index.tolist())
        next_obs, _ = extractor(nxt, next_index.tolist())
        reward, mask = torch.from_numpy(chunk_reward), torch.from_numpy(next_mask)
        return SteeringBatch(
            obs=obs.to(device), actions=self.head_actions(now).to(device), chunk_reward=reward.to(device),
            next_obs=next_obs.to(device), next_mask=mask.to(device), valid=self.chunk_valid(batch, device),
        )  # fmt: skip

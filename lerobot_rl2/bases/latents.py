"""Latent aggregation (SAFE / RL2-VLA): from per-step action-expert hidden states to one feature vector.

The raw latent of a candidate is (steps, tokens, width): the input of ``action_out_proj`` at every
denoising step. Two axes are reduced independently, each by one of:

====================  ==================================================  =========================
spec                  meaning                                             output size on that axis
====================  ==================================================  =========================
``mean``              mean over the axis                                  1
``first`` / ``last``  the first / last entry                              1
``index:<r>``         entry at relative position r ∈ [0, 1]               1
                      (``round(r · (n − 1))``)
``concat:<k>``        k evenly spaced entries, concatenated               k
====================  ==================================================  =========================

The aggregated feature has ``width · k_tokens · k_steps`` dims (k = 1 except for ``concat``), ordered
step-major then token. Default = RL2-VLA's: mean over action tokens, denoising step 0 (``first``).
Denoising steps are in sampling order: step 0 is the first (noisiest) step.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_rl2.configuration_rl2 import LatentConfig


def _indices(spec: str, n: int) -> list[int] | None:
    """Entries an aggregation keeps on an axis of length n (None for ``mean``)."""
    kind, _, arg = spec.partition(":")
    if kind == "mean":
        return None
    if kind == "first":
        return [0]
    if kind == "last":
        return [n - 1]
    if kind == "index":
        return [round(float(arg) * (n - 1))]
    if kind == "concat":
        k = int(arg)
        if k > n:
            raise ValueError(f"latent aggregation {spec!r} asks for {k} entries of an axis of length {n}")
        return torch.linspace(0, n - 1, k).round().long().tolist()
    raise ValueError(f"unknown latent aggregation {spec!r}")


def _reduce(x: Tensor, dim: int, spec: str) -> Tensor:
    """Reduce ``x`` along ``dim`` to a (possibly length-k) axis kept at ``dim``."""
    idx = _indices(spec, x.shape[dim])
    if idx is None:
        return x.mean(dim=dim, keepdim=True)
    return x.index_select(dim, torch.tensor(idx, device=x.device))


def token_aggregate(latents: Tensor, token_agg: str) -> Tensor:
    """(steps, *batch, tokens, width) → (steps, *batch, k_t·width): the token axis reduced only. This is what
    ``rl2-collect-rollouts`` stores per step, so the step aggregation can be chosen later
    (:func:`step_aggregate`)."""
    if latents.dim() < 3:
        raise ValueError(f"latents must be (steps, ..., tokens, width), got shape {tuple(latents.shape)}")
    return _reduce(latents, latents.dim() - 2, token_agg).flatten(-2)


def step_aggregate(per_step: Tensor, step_agg: str) -> Tensor:
    """(steps, *batch, F) → (*batch, k_s·F)."""
    x = _reduce(per_step, 0, step_agg)  # (k_s, *batch, F)
    return x.movedim(0, -2).flatten(-2)


def aggregate_latents(latents: Tensor, cfg: LatentConfig) -> Tensor:
    """(steps, *batch, tokens, width) → (*batch, feature_dim), ordered step-major then token. (Whether pi0's
    state token is among the tokens is decided at capture time: ``make_adapter(..., keep_state_token=not
    cfg.drop_state_token)``.) The two reductions act on different axes, so token-then-step == step-then-token."""
    return step_aggregate(token_aggregate(latents, cfg.token_agg), cfg.step_agg)


def latent_dim(cfg: LatentConfig, width: int, num_steps: int, num_tokens: int) -> int:
    """Feature size :func:`aggregate_latents` produces for the given raw latent sizes."""
    k_s = len(_indices(cfg.step_agg, num_steps) or [0])
    k_t = len(_indices(cfg.token_agg, num_tokens) or [0])
    return width * k_s * k_t

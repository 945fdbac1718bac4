"""Verifiers: score N candidate action chunks; the inference loop picks (selection is not their business).

Interface: :meth:`Verifier.score` gets the :class:`VerifierInput` of one replanning step and returns one
score per candidate, (B, P, S), higher is better, on the policy's device.

- ``critic`` — the steering head's pessimistic critic-ensemble value Q(e, a) (V-GPS style), on each
  prompt's latent and the candidate's normalized leading H x A block. Needs nothing beyond the head.
- ``random`` — i.i.d. uniform scores: the control for ablations.
- ``oracle`` — minus the distance to a ground-truth chunk (offline analysis on datasets); an error where
  the batch carries no ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .configuration_rl2 import VerifierConfig


@dataclass
class VerifierInput:
    """What a verifier may look at. ``actions`` (B, P, S, chunk, A) in robot units and ``actions_norm``
    in the base's normalized space; ``latents`` (B, P, D) per prompt; ``history`` (B, h, A) recent
    executed actions (h may be 0); ``ground_truth`` (B, chunk, A) when the batch has it."""

    observation: dict[str, Any]
    prompts: list[list[str]]
    actions: Tensor
    actions_norm: Tensor
    latents: Tensor
    history: Tensor | None = None
    ground_truth: Tensor | None = None


class Verifier:
    name = ""

    def score(self, inp: VerifierInput) -> Tensor:
        raise NotImplementedError


class CriticVerifier(Verifier):
    """Q(e, a) of the steering head's critic ensemble (mean − ρ·std)."""

    name = "critic"

    def __init__(self, steering_head: Any, horizon: int, action_dims: int):
        self.head = steering_head
        self.h, self.a = horizon, action_dims

    @torch.no_grad()
    def score(self, inp: VerifierInput) -> Tensor:
        b, p, s = inp.actions_norm.shape[:3]
        x = inp.actions_norm[..., : self.h, : self.a].reshape(b * p * s, -1)
        e = inp.latents.unsqueeze(2).expand(b, p, s, -1).reshape(b * p * s, -1)
        return self.head.value(e.to(x), x).reshape(b, p, s)


class RandomVerifier(Verifier):
    name = "random"

    def __init__(self, seed: int | None = None):
        self.gen = torch.Generator().manual_seed(seed) if seed is not None else None

    def score(self, inp: VerifierInput) -> Tensor:
        return torch.rand(inp.actions.shape[:3], generator=self.gen).to(inp.actions.device)


class OracleVerifier(Verifier):
    """−‖candidate − ground truth‖ over the chunk (RMSE in robot units)."""

    name = "oracle"

    def score(self, inp: VerifierInput) -> Tensor:
        if inp.ground_truth is None:
            raise ValueError(
                "--policy.verifier.type=oracle needs ground-truth action chunks (an 'action' chunk in the batch); "
                "it is for offline analysis on datasets, not for lerobot-eval in an environment."
            )
        gt = inp.ground_truth[:, None, None, : inp.actions.shape[3]].to(inp.actions)
        return -((inp.actions - gt) ** 2).mean(dim=(-1, -2)).sqrt()


def make_verifier(cfg: VerifierConfig, steering_head: Any, horizon: int, action_dims: int) -> Verifier:
    if cfg.type == "critic":
        return CriticVerifier(steering_head, horizon, action_dims)
    if cfg.type == "random":
        return RandomVerifier()
    if cfg.type == "oracle":
        return OracleVerifier()
    raise NotImplementedError(
        f"--policy.verifier.type={cfg.type} is not available in this version (critic, random, oracle are)."
    )

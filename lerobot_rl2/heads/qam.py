"""The steering head: QAM (Q-learning with Adjoint Matching) on VLA latents — plus its BC ablation.

Observation ``e`` = an aggregated action-expert latent (:mod:`lerobot_rl2.bases.latents`); action = the first
``H`` steps × first ``A`` dims of the base's *normalized* action chunk, flattened (H·A). Time follows the
plugin's RL² convention (:mod:`lerobot_rl2.bases.flow`): s = 0 noise, s = 1 data, u = dx/ds.

Networks (QAM's public agent, in PyTorch):

- ``critic``: an ensemble of K MLPs (4×512, LayerNorm) evaluated as one batched module
  (:class:`EnsembleMLP`, weights stacked on a leading K axis — no Python loop over critics), with an EMA
  ``target_critic`` (τ = 0.005);
- ``prior`` (f_β, QAM's ``actor_slow``): a BC flow-matching velocity field trained jointly; its EMA copy
  ``target_prior`` is the adjoint-matching *base* field;
- ``actor`` (f_θ, QAM's ``actor_fast``): the deployed field, trained by adjoint matching towards
  π_β(a|e)·exp(τ_inv·Q(e, a)).

The losses read top to bottom in :meth:`SteeringHead.compute_losses`: critic (chunked TD with a
pessimistic target mean − ρ·std), BC flow matching, adjoint matching. ``algo="bc"`` trains and deploys
the prior only (the paper's RL-vs-BC ablation; the critic is still trained so it can act as a verifier).
"""

from __future__ import annotations

import copy
import math

import torch
from torch import Tensor, nn

from lerobot_rl2.configuration_rl2 import SteeringConfig
from lerobot_rl2.heads.networks import (
    EnsembleMLP,
    SteeringBatch,
    VelocityField,
    add_update_counter,
)


def ensemble_std(q: Tensor) -> Tensor:
    """Std over the ensemble (dim 0) with ddof = 0, as QAM's ``jnp.std``."""
    return q.std(0, correction=0)


def sigma_schedule(s: float, h: float) -> float:
    """Memoryless noise schedule σ(s)² = 2(1 − s)/s, offset by h for stability (QAM)."""
    return math.sqrt(2.0 * (1.0 - s + h) / (s + h))


class SteeringHead(nn.Module):
    """QAM (``algo="qam"``) or BC prior (``algo="bc"``) on latents of size ``obs_dim``."""

    def __init__(self, cfg: SteeringConfig, obs_dim: int):
        super().__init__()
        if cfg.algo not in ("qam", "bc"):  # cql: CQLSteeringHead (make_steering_head picks)
            raise ValueError(f"SteeringHead implements qam and bc, not {cfg.algo!r}")
        self.cfg = cfg
        self.obs_dim = obs_dim
        self.act_dim = cfg.horizon * cfg.action_dims
        self.critic = EnsembleMLP(cfg.num_critics, obs_dim + self.act_dim, 1, cfg.hidden_dim, cfg.num_layers,
                                  layer_norm=cfg.critic_layer_norm)  # fmt: skip
        self.prior = VelocityField(obs_dim, self.act_dim, cfg.hidden_dim, cfg.num_layers)
        self.actor = VelocityField(obs_dim, self.act_dim, cfg.hidden_dim, cfg.num_layers)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.target_prior = copy.deepcopy(self.prior).requires_grad_(False)
        add_update_counter(self)

    # ------------------------------------------------------------------------------- inference
    @property
    def deployed(self) -> VelocityField:
        """The field used at inference: f_θ for QAM, the BC prior for ``bc`` (or ``inv_temperature == 0``)."""
        return self.prior if self.cfg.algo == "bc" or self.cfg.inv_temperature == 0 else self.actor

    def velocity(self, obs: Tensor, x: Tensor, s: float | Tensor) -> Tensor:
        """Deployed velocity u(e, x, s) in RL² time; x (B, H·A)."""
        return self.deployed(obs, x, s)

    def q_values(self, obs: Tensor, actions: Tensor, target: bool = False) -> Tensor:
        """Ensemble values (K, B)."""
        net = self.target_critic if target else self.critic
        return net(torch.cat([obs, actions], dim=-1)).squeeze(-1)

    def value(self, obs: Tensor, actions: Tensor, pessimistic: bool = True) -> Tensor:
        """Q(e, a) for ranking candidates: mean − ρ·std over the ensemble (or the mean). (B,)"""
        q = self.q_values(obs, actions)
        return q.mean(0) - self.cfg.pessimism * ensemble_std(q) if pessimistic else q.mean(0)

    @torch.no_grad()
    def sample(self, obs: Tensor, noise: Tensor | None = None, field: VelocityField | None = None) -> Tensor:
        """Euler-integrate the deployed field from noise (s = 0) to an action chunk (s = 1). (B, H·A)"""
        k = self.cfg.flow_steps
        x = torch.randn(obs.shape[0], self.act_dim, device=obs.device) if noise is None else noise
        u = (field or self.deployed).conditioned(obs)
        for i in range(k):
            x = x + u(x, i / k) / k
        if self.cfg.action_clip is not None:
            x = x.clamp(-self.cfg.action_clip, self.cfg.action_clip)
        return x

    # ------------------------------------------------------------------------------------ losses
    def critic_loss(self, b: SteeringBatch) -> tuple[Tensor, dict[str, float]]:
        """Chunked TD: y = Σγ^i r + γ^H·mask·(mean − ρ·std) Q_target(e', a'), a' from the current policy."""
        cfg = self.cfg
        with torch.no_grad():
            next_a = self.sample(b.next_obs)
            q_next = self.q_values(b.next_obs, next_a, target=True)
            q_next = q_next.mean(0) - cfg.pessimism * ensemble_std(q_next)
            target = b.chunk_reward + (cfg.discount**cfg.horizon) * b.next_mask * q_next
        q = self.q_values(b.obs, b.actions)
        loss = (((q - target.unsqueeze(0)) ** 2) * b.weights().unsqueeze(0)).mean()
        return loss, {"critic_loss": loss.item(), "q_mean": q.mean().item(), "q_std": ensemble_std(q).mean().item(),
                      "td_target_mean": target.mean().item()}  # fmt: skip

    def flow_loss(self, b: SteeringBatch) -> tuple[Tensor, dict[str, float]]:
        """BC flow matching of the prior: x_s = (1 − s)·x0 + s·a, regress u = a − x0 (valid chunks only)."""
        x0 = torch.randn_like(b.actions)
        s = torch.rand(b.actions.shape[0], 1, device=b.actions.device)
        xs = (1 - s) * x0 + s * b.actions
        loss = (((self.prior(b.obs, xs, s) - (b.actions - x0)) ** 2).mean(-1) * b.weights()).mean()
        return loss, {"flow_loss": loss.item()}

    def rollout(self, obs: Tensor, x0: Tensor) -> tuple[list[Tensor], Tensor, list[Tensor]]:
        """Memoryless-SDE forward rollout of f_θ: the states x_i before each step (no grad), the final x_K, and
        f_θ(x_i, s_i) at every step *with* grad to θ, which the adjoint-matching loss regresses (so f_θ is evaluated
        once per state, not again in the loss). The last step is a plain ODE step with the base field, as in QAM."""
        k = self.cfg.flow_steps
        h = 1.0 / k
        xs, us, x = [], [], x0
        actor = self.actor.conditioned(obs)
        with torch.no_grad():
            base = self.target_prior.conditioned(obs)
        for i in range(k):
            s = i * h
            xs.append(x)
            us.append(actor(x, s))
            with torch.no_grad():
                if i < k - 1:
                    drift = 2 * us[-1] - x / (s + h)
                    x = x + h * drift + math.sqrt(h) * sigma_schedule(s, h) * torch.randn_like(x)
                else:
                    x = x + h * base(x, s)
        return xs, x, us

    def terminal_adjoint(self, obs: Tensor, x_final: Tensor) -> Tensor:
        """ã_K = −τ_inv·∇ₐ mean_E Q_target(e, a) at the rollout's end (clipped action, as QAM)."""
        with torch.enable_grad():
            a = x_final.detach().requires_grad_(True)
            a_in = a.clamp(-self.cfg.action_clip, self.cfg.action_clip) if self.cfg.action_clip else a
            q = self.target_critic.conditioned(obs)(a_in).mean(0).sum()  # only a's columns in the backward
            (grad,) = torch.autograd.grad(q, a)
        return -self.cfg.inv_temperature * grad

    def lean_adjoint(self, obs: Tensor, xs: list[Tensor], terminal: Tensor) -> list[Tensor]:
        """Integrate the lean adjoint backwards with the *base* drift b(x, s) = 2·f_β(x, s) − x/s:
        ã_i = ã_{i+1} + h·J_b(x_i, s_i + h)ᵀ ã_{i+1}. Returns [ã_0, …, ã_{K−1}]."""
        k = self.cfg.flow_steps
        h = 1.0 / k
        adj = terminal
        adjs: list[Tensor] = [terminal] * k
        with torch.no_grad():
            base = self.target_prior.conditioned(obs)
        for i in reversed(range(k)):
            s_next = i * h + h
            with torch.enable_grad():
                x = xs[i].detach().requires_grad_(True)
                drift = 2 * base(x, s_next) - x / s_next
                (vjp,) = torch.autograd.grad(drift, x, grad_outputs=adj)
            adj = (adj + h * vjp).detach()
            adjs[i] = adj
        return adjs

    def adjoint_matching_loss(self, b: SteeringBatch) -> tuple[Tensor, dict[str, float]]:
        """Σ_i ‖2(f_θ − f_β)(x_i, s_i)/σ_i + σ_i·ã_i‖², averaged over the batch."""
        k = self.cfg.flow_steps
        h = 1.0 / k
        obs = b.obs
        xs, x_final, actor_u = self.rollout(obs, torch.randn_like(b.actions))
        adjs = self.lean_adjoint(obs, xs, self.terminal_adjoint(obs, x_final))
        x_all = torch.cat(xs)  # (K·B, D): one batched forward per network
        s_all = torch.cat([torch.full((x.shape[0], 1), i * h, device=x.device) for i, x in enumerate(xs)])
        sig = torch.tensor([sigma_schedule(i * h, h) for i in range(k)], device=obs.device)
        sig = sig.repeat_interleave(obs.shape[0]).unsqueeze(-1)
        with torch.no_grad():
            base = self.target_prior.conditioned(obs, k)(x_all, s_all)
        diff = torch.cat(actor_u) - base
        residual = 2 * diff / sig + sig * torch.cat(adjs)
        loss = (residual**2).sum(-1).reshape(k, -1).sum(0).mean()
        return loss, {"adjoint_loss": loss.item(), "adjoint_norm": adjs[-1].norm(dim=-1).mean().item()}

    def compute_losses(self, b: SteeringBatch) -> tuple[Tensor, dict[str, float]]:
        """critic + flow (+ adjoint matching for QAM); each term only moves its own network."""
        critic, info = self.critic_loss(b)
        flow, flow_info = self.flow_loss(b)
        total = critic + flow
        info.update(flow_info)
        if self.cfg.algo == "qam" and self.cfg.inv_temperature > 0:
            adj, adj_info = self.adjoint_matching_loss(b)
            total = total + adj
            info.update(adj_info)
        return total, info

    @torch.no_grad()
    def update_targets(self) -> None:
        """EMA: target ← (1 − τ)·target + τ·online, for the critic and the prior."""
        online = [*self.critic.parameters(), *self.prior.parameters()]
        target = [*self.target_critic.parameters(), *self.target_prior.parameters()]
        torch._foreach_lerp_(target, online, self.cfg.target_tau)  # one fused op, each tensor as lerp_ would

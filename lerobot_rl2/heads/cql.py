"""The CQL steering head (V-GPS style): a conservative critic ensemble and a SAC actor, on VLA latents.

For autoregressive bases (OpenVLA), where there is no flow to compose with: the actor proposes candidates, the
critic ranks them (``--policy.steering.algo=cql``).
"""

from __future__ import annotations

import copy
import math

import torch
from torch import Tensor, nn

from lerobot_rl2.configuration_rl2 import SteeringConfig
from lerobot_rl2.heads.networks import (
    MLP,
    EnsembleMLP,
    SteeringBatch,
    add_update_counter,
)


# ---------------------------------------------------------------------------------- CQL (V-GPS style)
class TanhGaussianActor(nn.Module):
    """π(a|e): a tanh-squashed diagonal Gaussian on [−scale, scale]^d (SAC / CQL actor)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, num_layers: int, scale: float):
        super().__init__()
        self.mlp = MLP(obs_dim, 2 * act_dim, hidden_dim, num_layers)
        self.scale = scale

    def forward(self, obs: Tensor, n: int | None = None, deterministic: bool = False) -> tuple[Tensor, Tensor]:
        """Reparameterized samples and log-probs: (B, d), (B,) — or (n, B, d), (n, B) when ``n`` is given."""
        mean, log_std = self.mlp(obs).chunk(2, dim=-1)
        std = log_std.clamp(-5.0, 2.0).exp()
        shape = (n, *mean.shape) if n is not None else mean.shape
        eps = torch.zeros(shape, device=obs.device) if deterministic else torch.randn(shape, device=obs.device)
        pre = mean + std * eps
        a = torch.tanh(pre)
        logp = (-0.5 * eps**2 - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (torch.log1p(-a.pow(2) + 1e-6) + math.log(self.scale)).sum(-1)
        return a * self.scale, logp


class CQLSteeringHead(nn.Module):
    """V-GPS-style conservative Q-learning on latents: a critic ensemble with the CQL(H) penalty and a SAC
    actor with a learned entropy temperature. For autoregressive bases (OpenVLA), where there is no flow to
    compose with: the actor proposes candidates, the critic ranks them."""

    def __init__(self, cfg: SteeringConfig, obs_dim: int):
        super().__init__()
        self.cfg = cfg
        self.obs_dim = obs_dim
        self.act_dim = cfg.horizon * cfg.action_dims
        self.scale = cfg.action_clip or 1.0
        self.critic = EnsembleMLP(cfg.num_critics, obs_dim + self.act_dim, 1, cfg.hidden_dim, cfg.num_layers,
                                  layer_norm=cfg.critic_layer_norm)  # fmt: skip
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.policy = TanhGaussianActor(obs_dim, self.act_dim, cfg.hidden_dim, cfg.num_layers, self.scale)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.cql_init_temperature)))
        self.target_entropy = -float(self.act_dim)
        add_update_counter(self)

    def q_values(self, obs: Tensor, actions: Tensor, target: bool = False) -> Tensor:
        net = self.target_critic if target else self.critic
        return net(torch.cat([obs, actions], dim=-1)).squeeze(-1)

    def value(self, obs: Tensor, actions: Tensor, pessimistic: bool = True) -> Tensor:
        q = self.q_values(obs, actions)
        return q.min(0).values if pessimistic else q.mean(0)

    @torch.no_grad()
    def sample(self, obs: Tensor, noise: Tensor | None = None, deterministic: bool = False) -> Tensor:
        return self.policy(obs, deterministic=deterministic)[0]

    def velocity(self, obs: Tensor, x: Tensor, s: float | Tensor) -> Tensor:
        raise NotImplementedError("a CQL head has no velocity field: use it with Gaussian perturbation (OpenVLA)")

    def _q_many(self, obs: Tensor, actions: Tensor) -> Tensor:
        """Q for n actions per observation: actions (n, B, d) → (K, B, n)."""
        n, b, _ = actions.shape
        q = self.q_values(obs.repeat(n, 1), actions.reshape(n * b, -1))
        return q.reshape(q.shape[0], n, b).transpose(1, 2)

    def compute_losses(self, b: SteeringBatch) -> tuple[Tensor, dict[str, float]]:
        """SAC TD loss + α_cql·(logsumexp_a Q − Q(data)) + actor loss + temperature loss."""
        cfg, n = self.cfg, 4
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_a, _ = self.policy(b.next_obs)
            q_next = self.q_values(b.next_obs, next_a, target=True).min(0).values
            target = b.chunk_reward + (cfg.discount**cfg.horizon) * b.next_mask * q_next
        q_data = self.q_values(b.obs, b.actions)
        td = ((q_data - target.unsqueeze(0)) ** 2).mean()
        with torch.no_grad():  # CQL(H) proposal actions with importance weights (V-GPS: uniform + policy)
            rand = (torch.rand(n, *b.actions.shape, device=b.actions.device) * 2 - 1) * self.scale
            logp_rand = torch.full((n, b.actions.shape[0]), -self.act_dim * math.log(2 * self.scale))
            pi_a, logp_pi = self.policy(b.obs, n=n)
            pi_next, logp_next = self.policy(b.next_obs, n=n)
        cat = torch.cat([
            self._q_many(b.obs, rand) - logp_rand.T.to(rand.device),
            self._q_many(b.obs, pi_a) - logp_pi.T,
            self._q_many(b.obs, pi_next) - logp_next.T,
        ], dim=-1)  # fmt: skip
        cql = (torch.logsumexp(cat, dim=-1) - q_data).mean()
        critic_loss = td + cfg.cql_alpha * cql
        a, logp = self.policy(b.obs)
        # the actor's loss must not train the critic: evaluate Q with detached critic parameters
        frozen = {k: v.detach() for k, v in self.critic.named_parameters()}
        q_pi = torch.func.functional_call(self.critic, frozen, (torch.cat([b.obs, a], dim=-1),)).squeeze(-1)
        actor_loss = (alpha * logp - q_pi.min(0).values).mean()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        total = critic_loss + actor_loss + alpha_loss
        info = {"critic_loss": td.item(), "cql_penalty": cql.item(), "actor_loss": actor_loss.item(),
                "alpha": alpha.item(), "q_mean": q_data.mean().item(), "entropy": -logp.mean().item()}  # fmt: skip
        return total, info

    @torch.no_grad()
    def update_targets(self) -> None:
        torch._foreach_lerp_(list(self.target_critic.parameters()), list(self.critic.parameters()), self.cfg.target_tau)

"""The steering head: QAM (Q-learning with Adjoint Matching) on VLA latents — plus its BC ablation.

Observation ``e`` = an aggregated action-expert latent (:mod:`lerobot_rl2.latents`); action = the first
``H`` steps × first ``A`` dims of the base's *normalized* action chunk, flattened (H·A). Time follows the
plugin's RL² convention (:mod:`lerobot_rl2.adapters`): s = 0 noise, s = 1 data, u = dx/ds.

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
import itertools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from .configuration_rl2 import SteeringConfig

# ------------------------------------------------------------------------------------------ networks
# Layer order and numerics follow QAM's Flax MLP (Dense → GELU(tanh approx.) → LayerNorm(eps 1e-6)), so
# the official checkpoints convert exactly (lerobot_rl2.qam_import).
LN_EPS = 1e-6


class MLP(nn.Module):
    """``num_layers`` hidden layers of ``hidden_dim`` (GELU, then optional LayerNorm), a linear output."""

    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int, num_layers: int, layer_norm: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for _ in range(num_layers):
            norm = nn.LayerNorm(hidden_dim, eps=LN_EPS) if layer_norm else nn.Identity()
            layers += [nn.Linear(d, hidden_dim), nn.GELU(approximate="tanh"), norm]
            d = hidden_dim
        layers.append(nn.Linear(d, out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class EnsembleLinear(nn.Module):
    """K independent linear layers applied at once: (K, B, in) → (K, B, out)."""

    def __init__(self, k: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(k, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(k, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """An ensemble of K MLPs as batched matmuls; input (B, in) or (K, B, in), output (K, B, out)."""

    def __init__(self, k: int, in_dim: int, out_dim: int, hidden_dim: int, num_layers: int, layer_norm: bool = True):
        super().__init__()
        self.k = k
        dims = [in_dim] + [hidden_dim] * num_layers
        self.hidden = nn.ModuleList(EnsembleLinear(k, a, b) for a, b in itertools.pairwise(dims))
        self.norm_scale = nn.ParameterList(nn.Parameter(torch.ones(k, 1, hidden_dim)) for _ in range(num_layers))
        self.norm_bias = nn.ParameterList(nn.Parameter(torch.zeros(k, 1, hidden_dim)) for _ in range(num_layers))
        self.layer_norm = layer_norm
        self.out = EnsembleLinear(k, dims[-1], out_dim)

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.k, -1, -1)
        for lin, g, b in zip(self.hidden, self.norm_scale, self.norm_bias, strict=True):
            x = F.gelu(lin(x), approximate="tanh")
            if self.layer_norm:
                x = F.layer_norm(x, x.shape[-1:], eps=LN_EPS) * g + b
        return self.out(x)


class VelocityField(nn.Module):
    """u(e, x, s): a flow-matching velocity on flattened action chunks, conditioned on the latent e."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, num_layers: int):
        super().__init__()
        self.mlp = MLP(obs_dim + act_dim + 1, act_dim, hidden_dim, num_layers)

    def forward(self, obs: Tensor, x: Tensor, s: Tensor | float) -> Tensor:
        if not torch.is_tensor(s):
            s = torch.full((x.shape[0], 1), float(s), device=x.device, dtype=x.dtype)
        s = s.reshape(x.shape[0], 1).to(x.dtype)
        return self.mlp(torch.cat([obs, x, s], dim=-1))


# ------------------------------------------------------------------------------------- the method
@dataclass
class SteeringBatch:
    """One offline-RL minibatch. ``actions``: (B, H·A) normalized; ``chunk_reward``: Σγ^i r (B,);
    ``next_mask``: 0 where a terminal falls inside the chunk (B,); ``valid``: 1 where all H actions of the chunk lie
    inside the episode, 0 where it runs past the episode's end (QAM's ``valid[..., -1]``: such chunks are left out
    of the critic and BC losses); None: every chunk is valid."""

    obs: Tensor
    actions: Tensor
    chunk_reward: Tensor
    next_obs: Tensor
    next_mask: Tensor
    valid: Tensor | None = None

    def weights(self) -> Tensor:
        """``valid`` as per-sample loss weights (B,), ones when absent."""
        return torch.ones_like(self.chunk_reward) if self.valid is None else self.valid.to(self.chunk_reward.dtype)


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
        field = field or self.deployed
        for i in range(k):
            x = x + field(obs, x, i / k) / k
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

    def rollout(self, obs: Tensor, x0: Tensor) -> tuple[list[Tensor], Tensor]:
        """Memoryless-SDE forward rollout of f_θ (no grad): states before each step, and the final x_K.
        The last step is a plain ODE step with the base field, as in QAM."""
        k = self.cfg.flow_steps
        h = 1.0 / k
        xs, x = [], x0
        with torch.no_grad():
            for i in range(k):
                s = i * h
                xs.append(x)
                if i < k - 1:
                    drift = 2 * self.actor(obs, x, s) - x / (s + h)
                    x = x + h * drift + math.sqrt(h) * sigma_schedule(s, h) * torch.randn_like(x)
                else:
                    x = x + h * self.target_prior(obs, x, s)
        return xs, x

    def terminal_adjoint(self, obs: Tensor, x_final: Tensor) -> Tensor:
        """ã_K = −τ_inv·∇ₐ mean_E Q_target(e, a) at the rollout's end (clipped action, as QAM)."""
        with torch.enable_grad():
            a = x_final.detach().requires_grad_(True)
            a_in = a.clamp(-self.cfg.action_clip, self.cfg.action_clip) if self.cfg.action_clip else a
            q = self.q_values(obs, a_in, target=True).mean(0).sum()
            (grad,) = torch.autograd.grad(q, a)
        return -self.cfg.inv_temperature * grad

    def lean_adjoint(self, obs: Tensor, xs: list[Tensor], terminal: Tensor) -> list[Tensor]:
        """Integrate the lean adjoint backwards with the *base* drift b(x, s) = 2·f_β(x, s) − x/s:
        ã_i = ã_{i+1} + h·J_b(x_i, s_i + h)ᵀ ã_{i+1}. Returns [ã_0, …, ã_{K−1}]."""
        k = self.cfg.flow_steps
        h = 1.0 / k
        adj = terminal
        adjs: list[Tensor] = [terminal] * k
        for i in reversed(range(k)):
            s_next = i * h + h
            with torch.enable_grad():
                x = xs[i].detach().requires_grad_(True)
                drift = 2 * self.target_prior(obs, x, s_next) - x / s_next
                (vjp,) = torch.autograd.grad(drift, x, grad_outputs=adj)
            adj = (adj + h * vjp).detach()
            adjs[i] = adj
        return adjs

    def adjoint_matching_loss(self, b: SteeringBatch) -> tuple[Tensor, dict[str, float]]:
        """Σ_i ‖2(f_θ − f_β)(x_i, s_i)/σ_i + σ_i·ã_i‖², averaged over the batch."""
        k = self.cfg.flow_steps
        h = 1.0 / k
        obs = b.obs
        xs, x_final = self.rollout(obs, torch.randn_like(b.actions))
        adjs = self.lean_adjoint(obs, xs, self.terminal_adjoint(obs, x_final))
        x_all = torch.cat(xs)  # (K·B, D): one batched forward per network
        s_all = torch.cat([torch.full((x.shape[0], 1), i * h, device=x.device) for i, x in enumerate(xs)])
        obs_all = obs.repeat(k, 1)
        sig = torch.tensor([sigma_schedule(i * h, h) for i in range(k)], device=obs.device)
        sig = sig.repeat_interleave(obs.shape[0]).unsqueeze(-1)
        with torch.no_grad():
            base = self.target_prior(obs_all, x_all, s_all)
        diff = self.actor(obs_all, x_all, s_all) - base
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
        tau = self.cfg.target_tau
        for online, target in ((self.critic, self.target_critic), (self.prior, self.target_prior)):
            for p, tp in zip(online.parameters(), target.parameters(), strict=True):
                tp.lerp_(p, tau)


def add_update_counter(head: nn.Module) -> None:
    """Buffers that make a training run's noise a function of the update number (saved in the checkpoint, so a
    resumed run draws what an uninterrupted one does): ``updates`` so far and ``noise_seed`` (-1 until the first
    update draws it from torch's RNG, which lerobot-train seeds with ``--seed``). See ``RL2Policy.forward``."""
    head.register_buffer("updates", torch.zeros((), dtype=torch.long))
    head.register_buffer("noise_seed", torch.full((), -1, dtype=torch.long))


UPDATE_COUNTERS = ("updates", "noise_seed")


def network_param_groups(head: nn.Module) -> list[dict]:
    """One optimizer parameter group per trainable network of a steering head (critic, prior, actor / policy;
    loose parameters such as CQL's temperature form one more), for per-network gradient clipping."""
    groups = [{"name": n, "params": [p for p in m.parameters() if p.requires_grad]} for n, m in head.named_children()]
    loose = [p for p in head.parameters(recurse=False) if p.requires_grad]
    if loose:
        groups.append({"name": "other", "params": loose})
    return [g for g in groups if g["params"]]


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
        for p, tp in zip(self.critic.parameters(), self.target_critic.parameters(), strict=True):
            tp.lerp_(p, self.cfg.target_tau)


def make_steering_head(cfg: SteeringConfig, obs_dim: int) -> SteeringHead | CQLSteeringHead:
    """The steering head for ``--policy.steering.algo``: ``qam`` / ``bc`` (flow) or ``cql`` (Gaussian actor)."""
    return CQLSteeringHead(cfg, obs_dim) if cfg.algo == "cql" else SteeringHead(cfg, obs_dim)

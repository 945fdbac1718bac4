"""The networks of the steering heads, and the batch they train on.

Layer order and numerics follow QAM's Flax MLP (Dense → GELU(tanh approx.) → LayerNorm(eps 1e-6)), so the official
checkpoints convert exactly (:mod:`lerobot_rl2.heads.qam_import`). :func:`add_update_counter` and
:func:`network_param_groups` are shared by every head (:mod:`.qam`, :mod:`.cql`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

# ------------------------------------------------------------------------------------------ networks
# Layer order and numerics follow QAM's Flax MLP (Dense → GELU(tanh approx.) → LayerNorm(eps 1e-6)), so
# the official checkpoints convert exactly (lerobot_rl2.heads.qam_import).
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


def _time_column(s: Tensor | float, x: Tensor) -> Tensor:
    """The flow time as one column per row of ``x``."""
    if not torch.is_tensor(s):
        return torch.full((x.shape[0], 1), float(s), device=x.device, dtype=x.dtype)
    return s.reshape(x.shape[0], 1).to(x.dtype)


class VelocityField(nn.Module):
    """u(e, x, s): a flow-matching velocity on flattened action chunks, conditioned on the latent e."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, num_layers: int):
        super().__init__()
        self.obs_dim = obs_dim
        self.mlp = MLP(obs_dim + act_dim + 1, act_dim, hidden_dim, num_layers)

    def forward(self, obs: Tensor, x: Tensor, s: Tensor | float) -> Tensor:
        return self.mlp(torch.cat([obs, x, _time_column(s, x)], dim=-1))

    def conditioned(self, obs: Tensor, repeats: int = 1) -> Callable[[Tensor, Tensor | float], Tensor]:
        """u(e, ·, ·) at fixed latents ``obs`` (B, d): ``f(x, s)`` for x of ``repeats``·B rows (``repeats`` stacked
        copies of the batch, e.g. every flow step at once). The first layer's latent part, most of the input (1024
        of 1053 columns at the paper's sizes), is computed once for all the (x, s) it is called with, in the
        forward and in the weights' gradient; equal to :meth:`forward` up to float rounding."""
        first, rest = self.mlp.net[0], self.mlp.net[1:]
        d = self.obs_dim
        h_obs = F.linear(obs, first.weight[:, :d].contiguous(), first.bias)
        if repeats > 1:
            h_obs = h_obs.repeat(repeats, 1)
        w_xs = first.weight[:, d:].contiguous()

        def field(x: Tensor, s: Tensor | float) -> Tensor:
            return rest(h_obs + F.linear(torch.cat([x, _time_column(s, x)], dim=-1), w_xs))

        return field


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

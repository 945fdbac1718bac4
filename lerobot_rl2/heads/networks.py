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
# GELU's tanh approximation 0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³))) is x·σ(C1·x + C2·x³), as 0.5(1 + tanh u) = σ(2u).
_GELU_C1 = 2.0 * math.sqrt(2.0 / math.pi)
_GELU_C2 = _GELU_C1 * 0.044715


class _SigmoidFormGELU(torch.autograd.Function):
    """Tanh-approximate GELU through its sigmoid form, with a backward that reuses σ from the forward."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        s = torch.sigmoid_((x * x).mul_(_GELU_C2).add_(_GELU_C1).mul_(x))
        ctx.save_for_backward(x, s)
        return x * s

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        x, s = ctx.saved_tensors
        d = (x * x).mul_(3.0 * _GELU_C2).add_(_GELU_C1).mul_(x)  # x·u', u = C1·x + C2·x³
        return d.mul_(torch.addcmul(s, s, s, value=-1.0)).add_(s).mul_(grad)  # (σ + x·u'·σ(1 − σ))·grad


def gelu_tanh(x: Tensor) -> Tensor:
    """``F.gelu(x, approximate="tanh")`` (QAM's ``nn.gelu``), equal up to float rounding. On CPU it is computed as
    x·σ(C1·x + C2·x³): torch's CPU kernel evaluates tanh, several times the cost of a sigmoid there (the whole update
    with and without it: ``scripts/bench_qam.py --with_plain``). Elsewhere torch's fused kernel."""
    return _SigmoidFormGELU.apply(x) if x.device.type == "cpu" else F.gelu(x, approximate="tanh")


class TanhGELU(nn.Module):
    """:func:`gelu_tanh` as a layer."""

    def forward(self, x: Tensor) -> Tensor:
        return gelu_tanh(x)


class MLP(nn.Module):
    """``num_layers`` hidden layers of ``hidden_dim`` (GELU, then optional LayerNorm), a linear output."""

    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int, num_layers: int, layer_norm: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for _ in range(num_layers):
            norm = nn.LayerNorm(hidden_dim, eps=LN_EPS) if layer_norm else nn.Identity()
            layers += [nn.Linear(d, hidden_dim), TanhGELU(), norm]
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
        return self._after_first_linear(self.hidden[0](x))

    def _after_first_linear(self, z: Tensor) -> Tensor:
        """The network from the first layer's pre-activation z (K, B, hidden) on."""
        x = z
        for i, (lin, g, b) in enumerate(zip(self.hidden, self.norm_scale, self.norm_bias, strict=True)):
            x = gelu_tanh(lin(x) if i else x)
            if self.layer_norm:
                x = F.layer_norm(x, x.shape[-1:], eps=LN_EPS) * g + b
        return self.out(x)

    def conditioned(self, obs: Tensor) -> Callable[[Tensor], Tensor]:
        """The ensemble on inputs ``cat([obs, a])`` at fixed ``obs`` (B, d), as ``f(a)`` for a (B, in − d): the first
        layer's ``obs`` part is computed once, and a gradient with respect to ``a`` flows through a's columns only
        (not all ``in``). Equal to :meth:`forward` on the concatenation up to float rounding."""
        first, d = self.hidden[0], obs.shape[-1]
        h_obs = torch.baddbmm(first.bias, obs.unsqueeze(0).expand(self.k, -1, -1), first.weight[:, :d])
        w_rest = first.weight[:, d:]
        return lambda a: self._after_first_linear(h_obs + torch.bmm(a.unsqueeze(0).expand(self.k, -1, -1), w_rest))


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

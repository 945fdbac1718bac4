"""Candidates for a flow-matching base (pi0, pi0.5, SmolVLA): compositional steering and its ablations.

**Where composition happens**: :func:`composed_velocity` — at every flow step, per candidate,
``u = w·u_vla + (1 − w)·u_rl`` on the leading H x A block the steering head covers (the other dims and
steps follow the VLA), ``w ~ clip(N(mean, std), 0, 1)`` per candidate or fixed (:func:`draw_weights`).

:class:`FlowCandidates` is the planner's generator (:mod:`lerobot_rl2.inference.planner`): a *probe* (one plain
sample per prompt, with that prompt's first candidate noise) gives the per-prompt latent e (RL2-VLA takes the head's
observation per prompt this way) and the detector's latent (prompt 0); then the mode's candidates, each prompt's
prefix encoded **once** and shared by its S samples: plain (``vanilla``, ``repeated``, ``rephrase``), repulsive
(``rbf``), composed with w = 0 (``rl``), half / half (``concat``), composed (``compose_always``, and
``compose_adaptive`` where the detector flags; its other observations take the probe of the current instruction,
``adaptive_fallback=vanilla``, or ``rephrase``'s candidates).

**Noise** (:func:`candidate_noise`): candidate 0 of each observation takes torch's global RNG — the B draws per
step that the base's own sampler makes in ``vanilla`` — and every other draw of the step (the other candidates'
noise, the composition weights) comes from a generator seeded from the global RNG's state, which it does not
advance. So every mode advances the global RNG exactly as ``vanilla`` does, and an observation that
``compose_adaptive`` leaves to the base (``adaptive_fallback=vanilla``) acts as in ``vanilla`` at every step: an
episode the detector never flags *is* the ``vanilla`` episode of the same seed (to float rounding), and the two
modes differ only where it flags. Modes that do the same computations draw the same numbers:
``compose_adaptive`` with an infinite band reproduces ``rephrase`` (fallback ``rephrase``) or ``vanilla``
(fallback ``vanilla``), with −∞ it reproduces ``compose_always``.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor

from lerobot_rl2.bases.flow import CandidateSampler, FlowContext, VelocityFn
from lerobot_rl2.bases.latents import step_aggregate, token_aggregate
from lerobot_rl2.configuration_rl2 import RL2Config, SamplingConfig
from lerobot_rl2.inference.planner import CandidateGroup, Probe, falls_back_to_base


def candidate_noise(b: int, n: int, chunk: int, dim: int) -> tuple[Tensor, torch.Generator]:
    """Flow noise of ``n`` candidates for each of ``b`` observations, (B·n, chunk, dim), and the generator of the
    step's other draws. Candidate 0 of observation i is ``torch.randn(b, chunk, dim)[i]`` from the global RNG (what
    the base's own sampler draws, LeRobot's ``sample_noise``); the rest come from the returned generator, seeded
    from the global RNG's state after that draw without advancing it (different at every step and seed)."""
    import hashlib

    first = torch.randn(b, 1, chunk, dim)
    state = hashlib.blake2b(torch.random.get_rng_state().numpy().tobytes(), digest_size=8).digest()
    gen = torch.Generator().manual_seed(int.from_bytes(state, "little") >> 1)
    if n == 1:
        return first.reshape(b, chunk, dim), gen
    rest = torch.randn(b, n - 1, chunk, dim, generator=gen)
    return torch.cat([first, rest], 1).reshape(b * n, chunk, dim), gen


def draw_weights(n: int, cfg: SamplingConfig, device: torch.device | str = "cpu",
                 generator: torch.Generator | None = None) -> Tensor:  # fmt: skip
    """Per-candidate composition weights: fixed, or clip(N(mean, std), 0, 1)."""
    if cfg.compose_weight is not None:
        return torch.full((n,), float(cfg.compose_weight), device=device)
    w = torch.randn(n, generator=generator) * cfg.compose_weight_std + cfg.compose_weight_mean
    return w.clamp(0.0, 1.0).to(device)


def composed_velocity(head: Any, latents: Tensor, w: Tensor, horizon: int, action_dims: int) -> VelocityFn:
    """u = w·u_vla + (1 − w)·u_rl on x[:, :H, :A]; ``latents`` (M, D) and ``w`` (M,) per candidate."""

    def fn(x: Tensor, s: float, ctx: FlowContext, u_base: Tensor, latent: Tensor) -> Tensor:
        m = x.shape[0]
        x_head = x[:, :horizon, :action_dims].reshape(m, -1)
        u_rl = head.velocity(latents, x_head, s).reshape(m, horizon, action_dims)
        ww = w.view(m, 1, 1)
        out = u_base.clone()
        out[:, :horizon, :action_dims] = ww * u_base[:, :horizon, :action_dims] + (1 - ww) * u_rl
        return out

    return fn


def repulsive_velocity(group_size: int, scale: float, until_s: float, dims: int) -> VelocityFn:
    """VLS-style diversity (``rbf``): while s < ``until_s`` (the early, noisy steps), push each candidate away
    from the others of the same observation along −∇ Σ_{i≠j} 1/(‖x_i − x_j‖ + ε) (unit-normalized)."""

    def fn(x: Tensor, s: float, ctx: FlowContext, u_base: Tensor, latent: Tensor) -> Tensor:
        if s >= until_s or group_size < 2:
            return u_base
        # lerobot-eval runs under inference_mode: leave it (and clone x out of it) to take a gradient
        with torch.inference_mode(False), torch.enable_grad():
            xx = x[..., :dims].clone().reshape(-1, group_size, x.shape[1] * dims).requires_grad_(True)
            d = torch.cdist(xx, xx) + torch.eye(group_size, device=x.device) * 1e9
            potential = (1.0 / (d + 1e-6)).sum()
            (g,) = torch.autograd.grad(potential, xx)
        g = (g / (g.norm() + 1e-12)).to(u_base)
        out = u_base.clone()
        out[..., :dims] = out[..., :dims] - scale * g.reshape(x.shape[0], x.shape[1], dims)
        return out

    return fn


class FlowCandidates:
    """The planner's candidates on a flow base (see the module docstring)."""

    def __init__(self, config: RL2Config, sampler: CandidateSampler, steering: Any):
        self.cfg = config
        self.sampler = sampler
        self.steering = steering
        self.gripper_dim, self.gripper_threshold = config.sampling.gripper_dim, config.sampling.gripper_threshold

    @property
    def mode(self) -> str:
        return self.cfg.mode

    def probe(self, batch: dict[str, Any], prompts: list[list[str]], p: int, s: int, guidance: Any = None) -> Probe:
        """Line 1: encode the B·P prefixes once each, draw the step's noise, and sample one plain probe per prompt
        (``guidance``: real-time chunking of every sample of the step, :mod:`lerobot_rl2.inference.rtc`)."""
        adapter = self.sampler.adapter
        b = len(prompts)
        noise, gen = candidate_noise(b, p * s, adapter.chunk_size, adapter.max_action_dim)
        noise = noise.to(adapter.device)
        ctx = self.sampler.encode(batch, prompts)  # B·P prefixes, once each
        probe_noise = noise.reshape(b * p, s, *noise.shape[1:])[:, 0]
        sample = adapter.sample(ctx, noise=probe_noise, guidance=guidance)
        per_step = token_aggregate(sample.latents, self.cfg.latent.token_agg)  # (steps, B·P, F)
        e = step_aggregate(per_step, self.cfg.latent.step_agg)  # (B·P, D)
        per_step0 = per_step.reshape(per_step.shape[0], b, p, -1)[:, :, 0]
        e_det = step_aggregate(per_step0, self.cfg.detector_latent.step_agg)  # (B, D_det), current prompt
        latents = {"latent": e.reshape(b, p, -1)[:, 0], "detector_latent": e_det, "per_step": per_step0}
        state = {"ctx": ctx, "sample": sample, "e": e, "noise": noise, "gen": gen, "p": p, "s": s, "guidance": guidance}
        return Probe(latents, state)

    def candidates(self, batch: dict[str, Any], prompts: list[list[str]], probe: Probe, flagged: Tensor
                   ) -> Iterator[CandidateGroup]:  # fmt: skip
        """Line 4-14: the mode's P x S candidates for every observation, then — where the base acts alone
        (``adaptive_fallback=vanilla``) — the probe itself for the observations the detector left unflagged."""
        st, b = probe.state, len(prompts)
        adapter = self.sampler.adapter
        fallback = falls_back_to_base(self.cfg)
        if fallback:  # the base alone: the probe of the current instruction (prompt 0)
            plain = self.sampler.unnormalize(st["sample"].actions).reshape(b, st["p"], adapter.chunk_size, -1)[:, 0]
            alone = [i for i in range(b) if not bool(flagged[i])]
            group = CandidateGroup(alone, plain[alone][:, None, None], torch.ones(len(alone), 1), verify=False)
            if len(alone) == b:  # nothing to steer or select: each probe is the action
                yield group
                return
        yield self._sampled(probe, flagged, b)
        if fallback and group.rows:
            yield group

    def _sampled(self, probe: Probe, flagged: Tensor, b: int) -> CandidateGroup:
        """The mode's candidates of every observation, with the per-candidate VLA weight drawn from the step's
        generator (:func:`candidate_noise`)."""
        st, adapter = probe.state, self.sampler.adapter
        sc, hc = self.cfg.sampling, self.cfg.steering
        p, s, noise = st["p"], st["s"], st["noise"]
        m = noise.shape[0]
        w = torch.ones(m)  # per-candidate VLA weight (1 = the base's own velocity)
        velocity_fn = None
        if self.mode in ("compose_always", "rl", "concat") or (self.mode == "compose_adaptive" and flagged.any()):
            if self.mode == "rl":
                w.zero_()
            elif self.mode == "concat":
                w.copy_(torch.ones(b, p, s).index_fill_(2, torch.arange(s // 2, s), 0.0).reshape(m))
            else:
                w.copy_(draw_weights(m, sc, generator=st["gen"]))
                if self.mode == "compose_adaptive":
                    w[(~flagged).repeat_interleave(p * s)] = 1.0
            e_rows = st["e"].repeat_interleave(s, dim=0)
            velocity_fn = composed_velocity(self.steering, e_rows, w.to(noise.device), hc.horizon, hc.action_dims)
        elif self.mode == "rbf":
            velocity_fn = repulsive_velocity(p * s, sc.rbf_scale, sc.rbf_until, hc.action_dims)
        if s == 1 and velocity_fn is None:
            out = st["sample"]  # one plain sample per prompt with the probe's noise: the probe *is* the candidate
        else:
            ctx = adapter.expand(st["ctx"], s)
            out = adapter.sample(ctx, noise=noise, velocity_fn=velocity_fn, return_latents=False,
                                 guidance=st["guidance"])  # fmt: skip
        act_norm = out.actions[..., : adapter.action_dim].reshape(b, p, s, adapter.chunk_size, -1)
        actions = self.sampler.unnormalize(out.actions).reshape(b, p, s, adapter.chunk_size, -1)
        return CandidateGroup(list(range(b)), actions, w.reshape(b, -1), act_norm, st["e"].reshape(b, p, -1))

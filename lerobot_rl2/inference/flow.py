"""Algorithm 1 of the RL² paper: candidates per mode, compositional steering, adaptive gating, selection.

**Where composition happens**: :func:`composed_velocity` — at every flow step, per candidate,
``u = w·u_vla + (1 − w)·u_rl`` on the leading H x A block the steering head covers (the other dims and
steps follow the VLA), ``w ~ clip(N(mean, std), 0, 1)`` per candidate or fixed (:func:`draw_weights`).

One replanning step (:meth:`RL2Planner.plan`), for B observations:

1. prompts: the current instruction plus rephrases (P of them; 1 for ``vanilla`` / ``repeated`` / ``rl`` /
   ``concat``), each prefix encoded **once** and shared by its S candidates;
2. a *probe*: one plain sample per prompt, with that prompt's first candidate noise, gives the per-prompt
   latent e (RL2-VLA takes the head's observation per prompt this way); the detector reads the latent of
   prompt 0;
3. candidates: plain (``vanilla``, ``repeated``, ``rephrase``), repulsive (``rbf``), composed with w = 0
   (``rl``), half/half (``concat``), composed (``compose_always``), or — ``compose_adaptive`` — composed only
   for the observations whose detector score reaches the conformal band at this step; the others get the
   probe of the current instruction itself (the default ``--policy.sampling.adaptive_fallback=vanilla``: the
   base acting alone, no candidates, no verifier) or, with ``adaptive_fallback=rephrase``, ``rephrase``'s
   candidates;
4. the verifier scores all candidates; selection picks the best prompt by mean score then its best sample
   (``hierarchical``, CoVer-style) or the flat argmax; the gripper is set by majority vote inside the chosen
   prompt group; the winning prompt becomes the instruction of the next step.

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

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from lerobot_rl2.bases.flow import CandidateSampler, FlowContext, VelocityFn
from lerobot_rl2.bases.latents import step_aggregate, token_aggregate
from lerobot_rl2.configuration_rl2 import RL2Config, SamplingConfig
from lerobot_rl2.heads.verifiers import Verifier, VerifierInput

PLAIN_MODES = ("vanilla", "repeated", "rephrase")
SINGLE_PROMPT_MODES = ("vanilla", "repeated", "rl", "concat")


def candidate_shape(mode: str, sc: SamplingConfig) -> tuple[int, int]:
    """(P prompts, S samples per prompt) of a mode: 1 x 1 for vanilla, 1 x P·S for the single-prompt modes."""
    if mode == "vanilla":
        return 1, 1
    if mode in SINGLE_PROMPT_MODES:
        return 1, sc.num_prompts * sc.samples_per_prompt
    return sc.num_prompts, sc.samples_per_prompt


def falls_back_to_base(cfg: RL2Config) -> bool:
    """Whether ``compose_adaptive``'s unflagged observations act as the base alone (``adaptive_fallback=vanilla``)."""
    return cfg.mode == "compose_adaptive" and cfg.sampling.adaptive_fallback == "vanilla"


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


def select(scores: Tensor, rule: str) -> tuple[Tensor, Tensor]:
    """(B, P, S) scores → chosen (prompt, sample) per observation."""
    b, _, s = scores.shape
    if rule == "hierarchical":
        p_idx = scores.mean(-1).argmax(-1)
        s_idx = scores[torch.arange(b), p_idx].argmax(-1)
    else:
        flat = scores.reshape(b, -1).argmax(-1)
        p_idx, s_idx = flat // s, flat % s
    return p_idx, s_idx


def gripper_vote(group: Tensor, chosen: Tensor, dim: int, threshold: float) -> Tensor:
    """Majority vote on the gripper inside the chosen prompt group: ``group`` (B, S, chunk, A), ``chosen``
    (B, chunk, A). Per step, if most samples are above ``threshold`` the gripper takes the median of those,
    else of the others (the lower middle value for even counts); a tie keeps the chosen sample's side."""
    g = group[..., dim]  # (B, S, chunk)
    closed = g > threshold
    n_closed, n = closed.sum(1), g.shape[1]
    chosen_closed = chosen[..., dim] > threshold
    side = torch.where(2 * n_closed == n, chosen_closed, 2 * n_closed > n)  # (B, chunk)
    masked = torch.where(closed == side.unsqueeze(1), g, torch.nan)
    out = chosen.clone()
    out[..., dim] = torch.nanmedian(masked, dim=1).values
    return out


def choose(scores: Tensor, actions: Tensor, rule: str, gripper_dim: int | None, gripper_threshold: float
           ) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """Selection (:func:`select`) then the gripper vote inside the chosen prompt group (:func:`gripper_vote`, when
    ``gripper_dim`` is set and there are several samples). ``actions`` (B, P, S, chunk, A) → (B, chunk, A)."""
    p_idx, s_idx = select(scores, rule)
    ar = torch.arange(scores.shape[0])
    chosen = actions[ar, p_idx, s_idx]
    if gripper_dim is not None and actions.shape[2] > 1:
        chosen = gripper_vote(actions[ar, p_idx], chosen, gripper_dim, gripper_threshold)
    return chosen, p_idx, s_idx


@dataclass
class StepTelemetry:
    """What happened at one replanning step, per observation."""

    step: int
    branch: list[str]
    detector_score: list[float | None]
    band: list[float | None]
    prompt: list[str]
    prompt_index: list[int]
    sample_index: list[int]
    spread: list[float]  # mean per-dim std of the candidate chunks
    # "prompts" per observation; "weights" per observation, the VLA weight w of each of its candidates;
    # "candidates_obs0" (N, chunk, A) observation 0's candidates (converted only where telemetry is written / plotted)
    extra: dict[str, Any] = field(default_factory=dict)


def spread(actions: Tensor) -> list[float]:
    """Mean per-dim std over the candidates of each observation ((B, P, S, chunk, A); 0 for one candidate)."""
    flat = actions.flatten(1, 2)
    if flat.shape[1] < 2:
        return [0.0] * flat.shape[0]
    return flat.std(1).mean((-1, -2)).tolist()


class RL2Planner:
    """Runs one replanning step of Algorithm 1 for a batch of observations."""

    def __init__(self, config: RL2Config, sampler: CandidateSampler, steering: Any, verifier: Verifier,
                 detector: Any = None):  # fmt: skip
        self.cfg = config
        self.sampler = sampler
        self.steering = steering
        self.verifier = verifier
        self.detector = detector
        # latents of the last step's current-prompt probe: "latent" (B, D) as the steering head sees it,
        # "detector_latent" (B, D_det), "per_step" (steps, B, F) token-aggregated (rl2-collect-rollouts stores it)
        self.last_latents: dict[str, Tensor] | None = None

    @property
    def mode(self) -> str:
        return self.cfg.mode

    @torch.no_grad()
    def plan(
        self, batch: dict[str, Any], prompts: list[list[str]], step: int, history: Tensor | None = None,
        band: Tensor | None = None,
    ) -> tuple[Tensor, list[int], StepTelemetry]:  # fmt: skip
        """Returns the chosen chunk (B, chunk, A) in robot units, the winning prompt index per observation,
        and the telemetry of this step. ``prompts``: per observation, at least P prompts (current first);
        ``band``: (B,) conformal-band values at this step (``compose_adaptive``)."""
        adapter = self.sampler.adapter
        sc = self.cfg.sampling
        p, s = candidate_shape(self.mode, sc)
        prompts = [ps[:p] for ps in prompts]
        b = len(prompts)
        m = b * p * s
        noise, gen = candidate_noise(b, p * s, adapter.chunk_size, adapter.max_action_dim)
        noise = noise.to(adapter.device)

        ctx = self.sampler.encode(batch, prompts)  # B·P prefixes, once each
        probe_noise = noise.reshape(b * p, s, *noise.shape[1:])[:, 0]
        probe = adapter.sample(ctx, noise=probe_noise)
        per_step = token_aggregate(probe.latents, self.cfg.latent.token_agg)  # (steps, B·P, F)
        e = step_aggregate(per_step, self.cfg.latent.step_agg)  # (B·P, D)
        per_step0 = per_step.reshape(per_step.shape[0], b, p, -1)[:, :, 0]
        e_det = step_aggregate(per_step0, self.cfg.detector_latent.step_agg)  # (B, D_det), current prompt
        self.last_latents = {"latent": e.reshape(b, p, -1)[:, 0], "detector_latent": e_det, "per_step": per_step0}

        branch = [self.mode] * b
        det_scores: list[float | None] = [None] * b
        band_vals: list[float | None] = [None] * b
        flagged = torch.zeros(b, dtype=torch.bool)
        fallback = falls_back_to_base(self.cfg)
        if self.mode == "compose_adaptive":
            if band is None:
                raise ValueError("compose_adaptive needs the conformal band values of this step")
            score = self.detector.step(e_det.to(self._det_device()))
            flagged = (score.cpu() >= band.cpu()).reshape(b)
            det_scores = [float(v) for v in score]
            band_vals = [float(v) for v in band]
            branch = ["compose" if f else sc.adaptive_fallback for f in flagged.tolist()]

        w = torch.ones(m)  # per-candidate VLA weight (1 = the base's own velocity), for the telemetry
        if fallback:  # the base alone: the probe of the current instruction (prompt 0)
            plain = self.sampler.unnormalize(probe.actions).reshape(b, p, adapter.chunk_size, -1)[:, 0]
        if fallback and not flagged.any():  # nothing to steer or select: each probe is the action
            actions = plain[:, None, None]
            chosen, p_idx, s_idx = plain, torch.zeros(b, dtype=torch.long), torch.zeros(b, dtype=torch.long)
            weights = [torch.ones(1)] * b
        else:
            actions, scores = self._candidates(batch, prompts, ctx, probe, e, noise, flagged, w, history, gen)
            chosen, p_idx, s_idx = choose(scores, actions, sc.selection, sc.gripper_dim, sc.gripper_threshold)
            weights = list(w.reshape(b, -1))
        cands = [actions[i].flatten(0, 1) for i in range(b)]  # what each observation chose from
        if fallback and flagged.any():  # the unflagged observations act as the base alone: their probe
            for i in (~flagged).nonzero().flatten().tolist():
                chosen[i], p_idx[i], s_idx[i], cands[i], weights[i] = plain[i], 0, 0, plain[i : i + 1], torch.ones(1)
        telemetry = StepTelemetry(
            step=step, branch=branch, detector_score=det_scores, band=band_vals,
            prompt=[prompts[i][int(p_idx[i])] for i in range(b)], prompt_index=p_idx.tolist(),
            sample_index=s_idx.tolist(), spread=[spread(c[None, None])[0] for c in cands],
            extra={"prompts": prompts, "weights": weights, "candidates_obs0": cands[0]},
        )  # fmt: skip
        return chosen, p_idx.tolist(), telemetry

    def _candidates(self, batch: dict[str, Any], prompts: list[list[str]], ctx: FlowContext, probe: Any, e: Tensor,
                    noise: Tensor, flagged: Tensor, w: Tensor, history: Tensor | None, gen: torch.Generator
                    ) -> tuple[Tensor, Tensor]:  # fmt: skip
        """Step 3-4 of :meth:`plan`: the mode's P x S candidates per observation (robot units, (B, P, S, chunk, A))
        and their verifier scores (B, P, S). ``w`` (M,) is filled in place with the per-candidate VLA weight, drawn
        from ``gen`` (:func:`candidate_noise`)."""
        adapter = self.sampler.adapter
        sc, st = self.cfg.sampling, self.cfg.steering
        p, s = candidate_shape(self.mode, sc)
        b, m = len(prompts), noise.shape[0]
        ctx = adapter.expand(ctx, s)
        e_rows = e.repeat_interleave(s, dim=0)
        velocity_fn = None
        if self.mode in ("compose_always", "rl", "concat") or (self.mode == "compose_adaptive" and flagged.any()):
            if self.mode == "rl":
                w.zero_()
            elif self.mode == "concat":
                w.copy_(torch.ones(b, p, s).index_fill_(2, torch.arange(s // 2, s), 0.0).reshape(m))
            else:
                w.copy_(draw_weights(m, sc, generator=gen))
                if self.mode == "compose_adaptive":
                    w[(~flagged).repeat_interleave(p * s)] = 1.0
            velocity_fn = composed_velocity(self.steering, e_rows, w.to(noise.device), st.horizon, st.action_dims)
        elif self.mode == "rbf":
            velocity_fn = repulsive_velocity(p * s, sc.rbf_scale, sc.rbf_until, st.action_dims)
        if s == 1 and velocity_fn is None:
            out = probe  # one plain sample per prompt with the probe's noise: the probe *is* the candidate
        else:
            out = adapter.sample(ctx, noise=noise, velocity_fn=velocity_fn, return_latents=False)
        act_norm = out.actions[..., : adapter.action_dim].reshape(b, p, s, adapter.chunk_size, -1)
        actions = self.sampler.unnormalize(out.actions).reshape(b, p, s, adapter.chunk_size, -1)
        gt = batch.get("action") if isinstance(batch.get("action"), Tensor) and batch["action"].dim() == 3 else None
        scores = self.verifier.score(VerifierInput(
            observation=batch, prompts=prompts, actions=actions, actions_norm=act_norm,
            latents=e.reshape(b, p, -1), history=history, ground_truth=gt,
        ))  # fmt: skip
        return actions, scores

    def _det_device(self) -> torch.device:
        return next(self.detector.parameters()).device

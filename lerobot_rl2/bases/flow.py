"""Base-VLA adapters: the one place where RL² touches pi0 / pi0.5 / SmolVLA internals.

Everything else in the plugin (steering head, detector, inference loop, latent extraction) talks to a
:class:`FlowVLAAdapter`:

* :meth:`FlowVLAAdapter.encode` — the *context* (image + language prefix, VLM KV cache) for a batch of
  (observation, prompt) rows, computed **once per prompt**; :meth:`FlowVLAAdapter.expand` shares each row's
  context across ``n`` candidates (cache ``batch_repeat_interleave``, no recomputation);
* :meth:`FlowVLAAdapter.velocity` — the base's velocity at any ``(x, s)`` for a batch of candidates, plus
  the action-expert latent: the input of ``action_out_proj`` (hidden states right before the velocity
  projection);
* :meth:`FlowVLAAdapter.sample` — Euler integration with an optional velocity override (composition happens in
  :mod:`lerobot_rl2.inference.flow`, through that hook), returning the final chunk and per-step latents.

**Time convention (the whole plugin uses it): RL² time ``s``**, QAM's: ``s = 0`` is noise, ``s = 1`` is
data, ``x_s = (1 − s)·ε + s·a`` and the velocity ``u = dx/ds ≈ a − ε``; Euler steps ``s_k = k/K``,
``x += u/K``. LeRobot integrates ``τ = 1 − s`` from 1 to 0 with ``x += dτ·v``, ``v ≈ ε − a``. The adapter
converts (``τ = 1 − s``, ``u = −v``) so callers never see LeRobot's direction; with ``u = −v`` the Euler
updates are bit-identical to LeRobot's own sampler.

Actions inside the adapter are in the base's *normalized* space, padded to ``max_action_dim``. :class:`CandidateSampler`
adds the base's processors: raw observations + prompt lists in, normalized and unnormalized candidate chunks out.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor

# an override ``(x, s, ctx, u_base, latent) -> u`` applied at every Euler step (RL² time)
VelocityFn = Callable[[Tensor, float, "FlowContext", Tensor, Tensor], Tensor]


@dataclass
class FlowContext:
    """The prefix of a batch of rows (one row = one observation with one prompt), shared by candidates.

    ``rows`` is the number of prefix rows; after :meth:`FlowVLAAdapter.expand`, tensors have
    ``rows * n`` entries ordered row-major (candidates of a row are adjacent).
    """

    rows: int
    n: int
    prefix_pad_masks: Tensor
    past_key_values: Any
    state: Tensor | None = None  # pi0 only: state enters the suffix
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return self.rows * self.n


@dataclass
class FlowSample:
    """Result of :meth:`FlowVLAAdapter.sample`. ``actions``: (M, chunk, max_action_dim), normalized.
    ``latents``: (steps, M, tokens, width) — the ``action_out_proj`` input at every step (when asked)."""

    actions: Tensor
    latents: Tensor | None = None
    noise: Tensor | None = None


class FlowVLAAdapter:
    """Adapter over a frozen flow-matching LeRobot policy. Use :func:`make_adapter` to build one."""

    kind: str = ""

    def __init__(self, policy: Any):
        self.policy = policy
        self.model = policy.model
        self.config = policy.config
        self._capture: list[Tensor] | None = None
        self._state_capture: list[Tensor] | None = None
        self._hook = self.model.action_out_proj.register_forward_hook(self._on_action_out_proj)

    def close(self) -> None:
        """Remove the latent-capture hook from the base (the adapter is unusable afterwards)."""
        self._hook.remove()

    # ---------------------------------------------------------------------------------- properties
    @property
    def chunk_size(self) -> int:
        return self.config.chunk_size

    @property
    def max_action_dim(self) -> int:
        return self.config.max_action_dim

    @property
    def action_dim(self) -> int:
        return self.config.output_features[ACTION].shape[0]

    @property
    def latent_width(self) -> int:
        return self.model.action_out_proj.in_features

    @property
    def num_steps(self) -> int:
        return int(getattr(self.config, "num_inference_steps", None) or self.config.num_steps)

    @property
    def device(self) -> torch.device:
        return self.model.action_out_proj.weight.device

    # ------------------------------------------------------------------------------- latent capture
    def _on_action_out_proj(self, module: Any, inputs: tuple[Tensor, ...], output: Tensor) -> None:
        if self._capture is not None:
            self._capture.append(inputs[0].detach())

    @contextlib.contextmanager
    def capture_latents(self) -> Iterator[list[Tensor]]:
        """Collect the input of ``action_out_proj`` of every forward inside the block (B, chunk, width)."""
        self._capture = []
        try:
            yield self._capture
        finally:
            self._capture = None

    # ---------------------------------------------------------------------------------- interface
    def encode(self, batch: dict[str, Tensor]) -> FlowContext:
        """Prefix context for ``batch`` (already through the base's preprocessor; one row per prompt)."""
        raise NotImplementedError

    def _denoise(self, ctx: FlowContext, x: Tensor, tau: Tensor) -> Tensor:
        """LeRobot velocity ``v`` at LeRobot time ``tau`` (shape (M,))."""
        raise NotImplementedError

    def expand(self, ctx: FlowContext, n: int) -> FlowContext:
        """Share each row's prefix with ``n`` candidates (in place on the cache; returns a new context)."""
        if ctx.n != 1:
            raise ValueError("expand() applies to an unexpanded context (n == 1)")
        if n == 1:
            return ctx
        ctx.past_key_values.batch_repeat_interleave(n)
        return FlowContext(
            rows=ctx.rows,
            n=n,
            prefix_pad_masks=ctx.prefix_pad_masks.repeat_interleave(n, dim=0),
            past_key_values=ctx.past_key_values,
            state=None if ctx.state is None else ctx.state.repeat_interleave(n, dim=0),
            extras=ctx.extras,
        )

    @torch.no_grad()
    def velocity(self, ctx: FlowContext, x: Tensor, s: float) -> tuple[Tensor, Tensor]:
        """Base velocity in RL² time, ``u = dx/ds`` at ``s`` (0 = noise), and the latent.

        Returns ``(u, latent)``: (M, chunk, max_action_dim) and (M, chunk, width).
        """
        tau = torch.tensor(1.0 - s, dtype=torch.float32, device=x.device).expand(x.shape[0])
        return self._velocity_at_tau(ctx, x, tau)

    def _velocity_at_tau(self, ctx: FlowContext, x: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
        with self.capture_latents() as cap:
            v = self._denoise(ctx, x, tau)
        return -v, self._latent_tokens(cap[-1])

    def _latent_tokens(self, action_tokens: Tensor) -> Tensor:
        """Tokens of the latent: the ``action_out_proj`` input (subclasses may prepend e.g. a state token)."""
        return action_tokens

    def sample_noise(self, m: int, generator: torch.Generator | None = None) -> Tensor:
        return torch.randn(
            (m, self.chunk_size, self.max_action_dim), generator=generator, dtype=torch.float32, device="cpu"
        ).to(self.device)

    @torch.no_grad()
    def sample(self, ctx: FlowContext, noise: Tensor | None = None, num_steps: int | None = None,
               velocity_fn: VelocityFn | None = None, return_latents: bool = True,
               generator: torch.Generator | None = None, guidance: Any = None) -> FlowSample:  # fmt: skip
        """Integrate from noise (s=0) to an action chunk (s=1) for all ``ctx.batch`` candidates.

        ``velocity_fn(x, s, ctx, u_base, latent)`` may replace the base velocity at each step (e.g. the
        composed velocity of compositional steering); ``None`` gives the base's own sampler exactly.
        ``guidance`` (:class:`~lerobot_rl2.inference.rtc.RTCGuidance`): real-time chunking, applied to the velocity
        the step would follow (the override's, else the base's).
        """
        k = num_steps or self.num_steps
        x = self.sample_noise(ctx.batch, generator) if noise is None else noise.to(self.device, torch.float32)
        if x.shape != (ctx.batch, self.chunk_size, self.max_action_dim):
            raise ValueError(
                f"noise has shape {tuple(x.shape)}, expected {(ctx.batch, self.chunk_size, self.max_action_dim)}"
            )
        x0 = x
        dt = -1.0 / k  # LeRobot's step; RL² time advances by -dt = 1/k
        latents = []
        for step in range(k):
            tau_val = 1.0 + step * dt
            tau = torch.tensor(tau_val, dtype=torch.float32, device=x.device).expand(x.shape[0])

            def step_velocity(x_in: Tensor, tau: Tensor = tau, s: float = 1.0 - tau_val) -> tuple[Tensor, Tensor]:
                u_in, lat_in = self._velocity_at_tau(ctx, x_in, tau)
                return (u_in if velocity_fn is None else velocity_fn(x_in, s, ctx, u_in, lat_in)), lat_in

            u, lat = step_velocity(x) if guidance is None else guidance.velocity(x, tau_val, step_velocity)
            x = x + (-dt) * u
            if return_latents:
                latents.append(lat)
        return FlowSample(actions=x, latents=torch.stack(latents) if return_latents else None, noise=x0)


class Pi0Adapter(FlowVLAAdapter):
    """pi0: SigLIP + Gemma prefix (images, language); the state token enters the action-expert suffix.

    With ``keep_state_token=True`` the latent also carries the state token's final hidden state as its
    first token, (M, 1 + chunk, width); by default it is dropped, as RL2-VLA does.
    """

    kind = "pi0"

    def __init__(self, policy: Any, keep_state_token: bool = False):
        super().__init__(policy)
        self.keep_state_token = keep_state_token and self.kind == "pi0"
        self._state_token: Tensor | None = None
        if self.keep_state_token:
            norm = self.model.paligemma_with_expert.gemma_expert.model.norm
            self._norm_hook = norm.register_forward_hook(self._on_expert_norm)

    def _on_expert_norm(self, module: Any, inputs: Any, output: Any) -> None:
        hidden = output[0] if isinstance(output, tuple) else output
        self._state_token = hidden[:, :1].detach().to(torch.float32)

    def _latent_tokens(self, action_tokens: Tensor) -> Tensor:
        if not self.keep_state_token:
            return action_tokens
        return torch.cat([self._state_token, action_tokens], dim=1)

    def _encode_paligemma_prefix(self, batch: dict[str, Tensor]) -> tuple[Tensor, Any]:
        """SigLIP + Gemma prefix KV cache (the same code path for pi0 and pi0.5)."""
        from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

        images, img_masks = self.policy._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        m = self.model
        with torch.no_grad():
            embs, pad, att = m.embed_prefix(images, img_masks, tokens, masks)
            att4d = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
            m.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"
            _, pkv = m.paligemma_with_expert.forward(
                attention_mask=att4d,
                position_ids=torch.cumsum(pad, dim=1) - 1,
                past_key_values=None,
                inputs_embeds=[embs, None],
                use_cache=True,
            )
        return pad, pkv

    def encode(self, batch: dict[str, Tensor]) -> FlowContext:
        pad, pkv = self._encode_paligemma_prefix(batch)
        state = self.policy.prepare_state(batch)
        return FlowContext(rows=pad.shape[0], n=1, prefix_pad_masks=pad, past_key_values=pkv, state=state)

    def _denoise(self, ctx: FlowContext, x: Tensor, tau: Tensor) -> Tensor:
        return self.model.denoise_step(
            state=ctx.state, prefix_pad_masks=ctx.prefix_pad_masks, past_key_values=ctx.past_key_values, x_t=x,
            timestep=tau,
        )  # fmt: skip


class Pi05Adapter(Pi0Adapter):
    """pi0.5: the discretized state is part of the prompt (prefix); time conditions the expert by adaRMS."""

    kind = "pi05"

    def encode(self, batch: dict[str, Tensor]) -> FlowContext:
        pad, pkv = self._encode_paligemma_prefix(batch)
        return FlowContext(rows=pad.shape[0], n=1, prefix_pad_masks=pad, past_key_values=pkv)

    def _denoise(self, ctx: FlowContext, x: Tensor, tau: Tensor) -> Tensor:
        return self.model.denoise_step(
            prefix_pad_masks=ctx.prefix_pad_masks, past_key_values=ctx.past_key_values, x_t=x, timestep=tau
        )


class SmolVLAAdapter(FlowVLAAdapter):
    """SmolVLA: SmolVLM prefix with the state token; the expert cross-attends to the VLM's K/V."""

    kind = "smolvla"

    def encode(self, batch: dict[str, Tensor]) -> FlowContext:
        from lerobot.policies.common.vla_utils import make_att_2d_masks

        images, img_masks = self.policy.prepare_images(batch)
        state = self.policy.prepare_state(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        m = self.model
        with torch.no_grad():
            embs, pad, att = m.embed_prefix(images, img_masks, tokens, masks, state=state)
            _, pkv = m.vlm_with_expert.forward(
                attention_mask=make_att_2d_masks(pad, att),
                position_ids=torch.cumsum(pad, dim=1) - 1,
                past_key_values=None,
                inputs_embeds=[embs, None],
                use_cache=True,
            )
        return FlowContext(rows=embs.shape[0], n=1, prefix_pad_masks=pad, past_key_values=pkv)

    def _denoise(self, ctx: FlowContext, x: Tensor, tau: Tensor) -> Tensor:
        return self.model.denoise_step(
            prefix_pad_masks=ctx.prefix_pad_masks, past_key_values=ctx.past_key_values, x_t=x, timestep=tau
        )


_ADAPTERS: dict[str, type[FlowVLAAdapter]] = {"pi0": Pi0Adapter, "pi05": Pi05Adapter, "smolvla": SmolVLAAdapter}


def make_adapter(policy: Any, keep_state_token: bool = False) -> FlowVLAAdapter:
    """The adapter for a loaded LeRobot base policy (by its registered type); ``keep_state_token`` (pi0 only)."""
    kind = policy.config.type
    if kind not in _ADAPTERS:
        raise ValueError(
            f"rl2 has no flow-matching adapter for base type {kind!r}; supported: {sorted(_ADAPTERS)} "
            "(OpenVLA goes through lerobot_rl2.bases.openvla)."
        )
    if kind == "smolvla" and not policy.config.use_cache:
        raise ValueError("rl2 needs the SmolVLA base's KV cache: set use_cache=true in its config.")
    if kind == "pi0":
        return Pi0Adapter(policy, keep_state_token=keep_state_token)
    return _ADAPTERS[kind](policy)


# ------------------------------------------------------------------------------ candidate sampler
@dataclass
class Candidates:
    """N = P prompts x S samples per observation. Shapes: ``actions``/``actions_norm``
    (B, P, S, chunk, action_dim); ``latents`` (steps, B, P, S, tokens, width) or None;
    ``prompts``: per observation, its P prompts."""

    actions: Tensor
    actions_norm: Tensor
    latents: Tensor | None
    prompts: list[list[str]]
    noise: Tensor


class CandidateSampler:
    """Raw observations + prompts → candidate action chunks, with one prefix per (observation, prompt)."""

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, keep_state_token: bool = False):
        self.adapter = make_adapter(policy, keep_state_token=keep_state_token)
        self.pre = preprocessor
        self.post = postprocessor

    def encode(self, batch: dict[str, Any], prompts: list[list[str]]) -> FlowContext:
        """Tokenize and encode every (observation, prompt) pair once: B * P prefix rows."""
        b = len(prompts)
        p = len(prompts[0])
        if any(len(ps) != p for ps in prompts):
            raise ValueError("every observation needs the same number of prompts")
        rows: dict[str, Any] = {}
        for key, value in batch.items():
            if isinstance(value, Tensor) and value.shape[:1] == (b,):
                rows[key] = value.repeat_interleave(p, dim=0)
            elif key != "task":
                rows[key] = value
        rows["task"] = [prompt for ps in prompts for prompt in ps]
        processed = self.pre(rows)
        return self.adapter.encode(processed)

    def unnormalize(self, actions_norm: Tensor) -> Tensor:
        """(M, chunk, max_action_dim) normalized → (M, chunk, action_dim) in robot units (same device)."""
        a = actions_norm[..., : self.adapter.action_dim]
        return self.post(a).to(a.device)

    @torch.no_grad()
    def sample(
        self,
        batch: dict[str, Any],
        prompts: list[list[str]],
        samples_per_prompt: int,
        noise: Tensor | None = None,
        velocity_fn: VelocityFn | None = None,
        return_latents: bool = True,
        generator: torch.Generator | None = None,
    ) -> Candidates:
        """``samples_per_prompt`` candidates for each of the P prompts of each of the B observations."""
        ctx = self.adapter.expand(self.encode(batch, prompts), samples_per_prompt)
        out = self.adapter.sample(ctx, noise, velocity_fn=velocity_fn, return_latents=return_latents,
                                  generator=generator)  # fmt: skip
        b, p, s = len(prompts), len(prompts[0]), samples_per_prompt
        act_norm = out.actions[..., : self.adapter.action_dim]
        shape = (b, p, s, *act_norm.shape[1:])
        lat = None
        if out.latents is not None:
            lat = out.latents.reshape(out.latents.shape[0], b, p, s, *out.latents.shape[2:])
        return Candidates(
            actions=self.unnormalize(out.actions).reshape(shape),
            actions_norm=act_norm.reshape(shape),
            latents=lat,
            prompts=prompts,
            noise=out.noise,
        )

"""Real-time chunking for RL² on a flow base: ``lerobot-rollout --inference.type=rtc --policy.path=<rl2 checkpoint>``.

LeRobot's RTC engine plans the next chunk in a background thread while the arm executes the current one, and passes
the executing chunk's leftover (``prev_chunk_left_over``, the actions not yet sent) and how many of them will be
sent while it plans (``inference_delay``) to ``RL2Policy.predict_action_chunk``.

**Where RTC guidance happens**: :meth:`RTCGuidance.velocity`. At every flow step of every sample a replanning step
draws (the probes and the candidates, composed or not), the velocity the sample would follow — the base's, or the
composed one of :func:`~lerobot_rl2.inference.flow.composed_velocity` — goes through LeRobot's own
``RTCProcessor.denoise_step``, the guidance the base gets under RTC: the predicted chunk is pulled towards the leftover
on its first steps (weight 1 up to ``inference_delay``, then LeRobot's prefix schedule up to ``execution_horizon``).
So ``vanilla`` under RTC is the base's own RTC sampler, and composition under RTC is the base's guidance applied to
the composed velocity. The conversion is the adapter's: LeRobot's velocity is ``v = −u`` at LeRobot time
``τ = 1 − s`` (:mod:`lerobot_rl2.bases.flow`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

# the step's velocity at any x: (u, latent), RL² direction (:meth:`FlowVLAAdapter.sample`)
StepVelocity = Callable[[Tensor], tuple[Tensor, Tensor]]


@dataclass
class RTCGuidance:
    """One replanning step's RTC inputs: ``leftover`` (B, T, A), the executing chunk's unsent actions in the base's
    normalized space (one row per observation; every sample of an observation is guided by its row)."""

    processor: Any  # lerobot.policies.rtc.modeling_rtc.RTCProcessor
    leftover: Tensor
    inference_delay: int
    execution_horizon: int | None = None

    def velocity(self, x: Tensor, tau: float, step_velocity: StepVelocity) -> tuple[Tensor, Tensor]:
        """The guided velocity ``u`` at ``x`` (M samples, observation-major) at LeRobot time ``tau``, and the latent of
        the unguided evaluation."""
        m, b = x.shape[0], self.leftover.shape[0]
        if m % b:
            raise ValueError(f"RTC guidance for {m} samples of {b} observations: not a whole number per observation")
        latent: list[Tensor] = []

        def lerobot_velocity(x_in: Tensor) -> Tensor:
            u, lat = step_velocity(x_in)
            latent.append(lat)
            return -u

        v = self.processor.denoise_step(
            x_t=x, prev_chunk_left_over=self.leftover.to(x).repeat_interleave(m // b, dim=0),
            inference_delay=self.inference_delay, time=tau, original_denoise_step_partial=lerobot_velocity,
            execution_horizon=self.execution_horizon,
        )  # fmt: skip
        return -v, latent[-1]


def make_rtc_processor(rtc_config: Any) -> Any:
    """LeRobot's RTC processor for ``rtc_config`` (an ``RTCConfig``; None: no RTC)."""
    if rtc_config is None:
        return None
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    return RTCProcessor(rtc_config)


def leftover_rows(prev_chunk_left_over: Tensor, b: int, action_dim: int) -> Tensor:
    """The engine's leftover as (B, T, A): (T, A) is one observation's; a clear error for any other shape."""
    prev = prev_chunk_left_over.unsqueeze(0) if prev_chunk_left_over.dim() == 2 else prev_chunk_left_over
    if prev.dim() != 3 or prev.shape[0] not in (1, b) or prev.shape[-1] != action_dim:
        raise ValueError(
            f"prev_chunk_left_over has shape {tuple(prev_chunk_left_over.shape)}; RTC needs the unsent actions of the "
            f"executing chunk as (T, {action_dim}) or (B={b}, T, {action_dim}), in robot units (what this policy's "
            "predict_action_chunk returned)."
        )
    return prev.expand(b, -1, -1) if prev.shape[0] != b else prev


def check_rtc_call(autoregressive: bool) -> None:
    """RTC guides a flow; refuse it for an autoregressive base and under ``torch.inference_mode`` (its guidance takes
    a gradient), each with what to do instead."""
    if autoregressive:
        raise ValueError(
            "Real-time chunking guides a flow-matching sampler and this rl2 policy's base is autoregressive (OpenVLA): "
            "run lerobot-rollout with --inference.type=sync."
        )
    if torch.is_inference_mode_enabled():
        raise RuntimeError(
            "RTC guidance takes a gradient and cannot run under torch.inference_mode(): call predict_action_chunk "
            "with inference_delay / prev_chunk_left_over under torch.no_grad() (LeRobot's RTC engine does)."
        )

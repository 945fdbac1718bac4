"""Algorithm 1 for an autoregressive base (OpenVLA): compositional steering as Gaussian perturbation.

OpenVLA decodes action *tokens*, so there is no velocity to compose with the steering head's. RL² (after
RoboMonkey) instead mixes the two policies' samples and widens them: **where the perturbation happens** is
:func:`gaussian_perturbation` — fit a per-dimension (diagonal, population-variance) Gaussian to an equal mix
of VLA and steering-head samples (``--policy.sampling.gaussian_initial``, 9 by default: ⌈9/2⌉ VLA + the rest
head), draw M candidates from it (``gaussian_samples``, 32), set the gripper to its bound on the side of
the mean (RoboMonkey's binarization), and clip every dim to the dataset's action bounds.

:class:`GaussianCandidates` is the planner's generator (:mod:`lerobot_rl2.inference.planner`) for such a base.
Candidates per mode, P prompts x S samples as for flow bases:

- ``vanilla``: greedy decoding (OpenVLA's own ``predict_action``); ``repeated`` / ``rephrase``: samples at
  ``--policy.openvla.temperature``; ``rl``: the steering head alone; ``concat``: half VLA, half head;
- ``compose_always``: per prompt, M Gaussian-perturbed candidates of the mixed samples;
- ``compose_adaptive``: the detector (on the current prompt's latent) vs its band decides, per observation,
  between ``compose_always`` candidates and its fallback: the base alone (greedy, ``adaptive_fallback=vanilla``,
  the default) or ``rephrase``'s candidates. Flagged and unflagged observations are planned as two groups (their
  candidate counts differ), unflagged first, so a band of +∞ reproduces the fallback mode and −∞
  reproduces ``compose_always`` draw for draw.

``rbf`` steers a flow and is refused for autoregressive bases at load time.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor

from lerobot_rl2.bases.openvla import OpenVLABase
from lerobot_rl2.configuration_rl2 import RL2Config
from lerobot_rl2.inference.planner import CandidateGroup, Probe, falls_back_to_base, rows_of

FLOW_ONLY_MODES = ("rbf",)


def gaussian_perturbation(samples: Tensor, m: int, low: Tensor, high: Tensor, gripper_dim: int | None = None,
                          gripper_threshold: float = 0.5) -> Tensor:  # fmt: skip
    """(G, K, A) samples in robot units → (G, m, A) draws from a per-dim N(mean, std) fitted to each group.

    The gripper (``gripper_dim``) is not drawn: it is ``high`` if the group's mean gripper ≥ ``gripper_threshold``,
    else ``low``. Every other dim is clipped to [``low``, ``high``]."""
    mu = samples.mean(1, keepdim=True)
    std = samples.std(1, unbiased=False, keepdim=True)  # population std, as RoboMonkey (numpy's default)
    draws = mu + std * torch.randn(samples.shape[0], m, samples.shape[2]).to(samples)
    low, high = low.to(samples), high.to(samples)
    draws = torch.maximum(torch.minimum(draws, high), low)
    if gripper_dim is not None:
        side = mu[..., gripper_dim] >= gripper_threshold  # (G, 1)
        draws[..., gripper_dim] = torch.where(side, high[gripper_dim], low[gripper_dim]).expand(-1, m)
    return draws


class GaussianCandidates:
    """The planner's candidates on an :class:`~lerobot_rl2.bases.openvla.OpenVLABase` (see the module docstring)."""

    def __init__(self, config: RL2Config, base: OpenVLABase, steering: Any):
        if config.mode in FLOW_ONLY_MODES:
            raise ValueError(
                f"--policy.mode={config.mode} guides a flow-matching sampler; the OpenVLA base is autoregressive. "
                "Use rephrase / repeated, or compose_always / compose_adaptive (Gaussian perturbation)."
            )
        self.cfg = config
        self.base = base
        self.steering = steering
        sc = config.sampling
        if sc.gripper_dim is not None:
            self.gripper_dim, self.gripper_threshold = sc.gripper_dim, sc.gripper_threshold
        else:  # OpenVLA's un-normalized dim is its gripper; binarize at the middle of its range
            self.gripper_dim = base.gripper_dim
            g = self.gripper_dim
            self.gripper_threshold = 0.0 if g is None else float((base.low[g] + base.high[g]) / 2)

    @property
    def mode(self) -> str:
        return self.cfg.mode

    def _head(self, latents: Tensor, n: int) -> Tensor:
        """(b, p, D) latents → (b, p, n, A) steering-head actions in robot units, clipped to the bounds."""
        b, p, _ = latents.shape
        obs = latents.reshape(b * p, -1).repeat_interleave(n, 0)
        dev = next(self.steering.parameters()).device
        a = self.steering.sample(obs.to(dev)).reshape(b, p, n, -1).float().cpu()
        return self.base.clip(self.base.unnormalize(a))

    def _candidates(self, sub: dict[str, Any], prompts: list[list[str]], latents: Tensor, s: int,
                    compose: bool) -> tuple[Tensor, Tensor]:  # fmt: skip
        """(b, p, n, A) candidates for one group and the per-candidate VLA weight (1 VLA, 0 head)."""
        sc, temp = self.cfg.sampling, self.cfg.openvla.temperature
        if compose:
            k = sc.gaussian_initial
            n_vla = math.ceil(k / 2)
            mix = torch.cat([self.base.sample(sub, prompts, n_vla, temp), self._head(latents, k - n_vla)], dim=2)
            b, p = mix.shape[:2]
            draws = gaussian_perturbation(mix.flatten(0, 1), sc.gaussian_samples, self.base.low, self.base.high,
                                          self.gripper_dim, self.gripper_threshold)  # fmt: skip
            return draws.reshape(b, p, sc.gaussian_samples, -1), torch.full((b, p, sc.gaussian_samples), n_vla / k)
        if self.mode == "vanilla" or falls_back_to_base(self.cfg):  # the base alone: greedy on the current instruction
            a = self.base.sample(sub, [ps[:1] for ps in prompts], 1, temperature=0.0)
            return a, torch.ones(a.shape[:3])
        if self.mode == "rl":
            a = self._head(latents, s)
            return a, torch.zeros(a.shape[:3])
        if self.mode == "concat":
            n_head = s // 2
            a = torch.cat([self.base.sample(sub, prompts, s - n_head, temp), self._head(latents, n_head)], dim=2)
            w = torch.ones(a.shape[:3])
            w[..., s - n_head :] = 0.0
            return a, w
        a = self.base.sample(sub, prompts, s, temp)  # repeated / rephrase / compose_adaptive's rephrase fallback
        return a, torch.ones(a.shape[:3])

    def probe(self, batch: dict[str, Any], prompts: list[list[str]], p: int, s: int, guidance: Any = None) -> Probe:
        """Line 1: the hidden state before the first action token, per prompt (deterministic). ``guidance`` is always
        None here: real-time chunking guides a flow, and ``RL2Policy`` refuses it for this base before planning
        (:func:`~lerobot_rl2.inference.rtc.check_rtc_call`)."""
        latents = self.base.latents(batch, prompts).cpu()  # (B, P, D)
        e0 = latents[:, 0]
        return Probe({"latent": e0, "detector_latent": e0, "per_step": e0.unsqueeze(0)}, {"latents": latents, "s": s})

    def candidates(self, batch: dict[str, Any], prompts: list[list[str]], probe: Probe, flagged: Tensor
                   ) -> Iterator[CandidateGroup]:  # fmt: skip
        """Line 4-14: the observations to compose (flagged, or every one in ``compose_always``) and the others are
        two groups, the others first (their candidate counts differ), so that a band of +∞ reproduces the fallback
        mode and −∞ ``compose_always`` draw for draw."""
        b, latents = len(prompts), probe.state["latents"]
        compose_rows = flagged | (self.mode == "compose_always")
        for compose in (False, True):
            idx = [i for i in range(b) if bool(compose_rows[i]) == compose]
            if not idx:
                continue
            sub = rows_of(batch, idx, b)
            actions, w = self._candidates(sub, [prompts[i] for i in idx], latents[idx], probe.state["s"], compose)
            actions = actions.unsqueeze(3)  # (n, p, k, chunk=1, A)
            verify = compose or not falls_back_to_base(self.cfg)  # the base alone: one candidate, nothing to verify
            norm = self.base.normalize(actions) if verify else None
            yield CandidateGroup(idx, actions, w.reshape(len(idx), -1), norm, latents[idx], verify)

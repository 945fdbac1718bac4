"""Verifiers: score N candidate action chunks; the inference loop picks (selection is not their business).

Interface: :meth:`Verifier.score` gets the :class:`VerifierInput` of one replanning step and returns one
score per candidate, (B, P, S), higher is better, on the policy's device.

- ``critic`` — the steering head's pessimistic critic-ensemble value Q(e, a) (V-GPS style), on each
  prompt's latent and the candidate's normalized leading H x A block. Needs nothing beyond the head.
- ``random`` — i.i.d. uniform scores: the control for ablations.
- ``oracle`` — minus the distance to a ground-truth chunk (offline analysis on datasets); an error where
  the batch carries no ground truth.
- ``contrastive`` — a CoVer-style model trained on demonstrations (:mod:`lerobot_rl2.heads.contrastive`,
  ``rl2-train-verifier``): cosine of the image + instruction embedding and the executed-history + candidate
  embedding.
- ``remote`` — an HTTP client for verifier servers in RoboMonkey's format (``POST /process`` with
  ``instruction``, ``image`` / ``image_path`` and ``action`` → ``{"rewards": [...]}``): timeouts, retries, a
  clear error when the server is down, slow or answers with the wrong number of scores — or, with
  ``--policy.verifier.fallback=critic``, a logged fallback to the critic verifier.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lerobot_rl2.configuration_rl2 import VerifierConfig


@dataclass
class VerifierInput:
    """What a verifier may look at. ``actions`` (B, P, S, chunk, A) in robot units and ``actions_norm``
    in the base's normalized space; ``latents`` (B, P, D) per prompt; ``history`` (B, h, A) recent
    executed actions (h may be 0); ``ground_truth`` (B, chunk, A) when the batch has it."""

    observation: dict[str, Any]
    prompts: list[list[str]]
    actions: Tensor
    actions_norm: Tensor
    latents: Tensor
    history: Tensor | None = None
    ground_truth: Tensor | None = None


class Verifier:
    name = ""

    def score(self, inp: VerifierInput) -> Tensor:
        raise NotImplementedError


class CriticVerifier(Verifier):
    """Q(e, a) of the steering head's critic ensemble (mean − ρ·std)."""

    name = "critic"

    def __init__(self, steering_head: Any, horizon: int, action_dims: int):
        self.head = steering_head
        self.h, self.a = horizon, action_dims

    @torch.no_grad()
    def score(self, inp: VerifierInput) -> Tensor:
        b, p, s = inp.actions_norm.shape[:3]
        x = inp.actions_norm[..., : self.h, : self.a].reshape(b * p * s, -1)
        e = inp.latents.unsqueeze(2).expand(b, p, s, -1).reshape(b * p * s, -1)
        return self.head.value(e.to(x), x).reshape(b, p, s)


class RandomVerifier(Verifier):
    name = "random"

    def __init__(self, seed: int | None = None):
        self.gen = torch.Generator().manual_seed(seed) if seed is not None else None

    def score(self, inp: VerifierInput) -> Tensor:
        return torch.rand(inp.actions.shape[:3], generator=self.gen).to(inp.actions.device)


class OracleVerifier(Verifier):
    """−‖candidate − ground truth‖ over the chunk (RMSE in robot units)."""

    name = "oracle"

    def score(self, inp: VerifierInput) -> Tensor:
        if inp.ground_truth is None:
            raise ValueError(
                "--policy.verifier.type=oracle needs ground-truth action chunks (an 'action' chunk in the batch); "
                "it is for offline analysis on datasets, not for lerobot-eval in an environment."
            )
        gt = inp.ground_truth[:, None, None, : inp.actions.shape[3]].to(inp.actions)
        return -((inp.actions - gt) ** 2).mean(dim=(-1, -2)).sqrt()


class RemoteVerifierError(RuntimeError):
    """The remote verifier server could not score the candidates."""


def _png_b64(image: Tensor) -> str:
    """(3, H, W) float in [0, 1] (or uint8 HWC) → base64 PNG."""
    from PIL import Image

    arr = image.detach().cpu()
    if arr.dtype != torch.uint8:
        arr = (arr.clamp(0, 1) * 255).round().to(torch.uint8)
    if arr.shape[0] in (1, 3):
        arr = arr.permute(1, 2, 0)
    buf = io.BytesIO()
    Image.fromarray(arr.numpy()).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


class RemoteVerifier(Verifier):
    """Client of a RoboMonkey-style verifier server: one ``POST /process`` per observation, scoring every
    candidate's first action (RoboMonkey) or its whole chunk (``remote_action_format=chunk``)."""

    name = "remote"

    def __init__(self, cfg: VerifierConfig, fallback: Verifier | None = None, image_key: str | None = None):
        self.url = cfg.remote_url.rstrip("/") + "/process"
        self.timeout = cfg.remote_timeout_s
        self.retries = cfg.remote_retries
        self.action_format = cfg.remote_action_format
        self.fallback = fallback
        self.image_key = image_key

    def _post(self, payload: dict[str, Any], n: int) -> list[float]:
        data = json.dumps(payload).encode()
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                req = urllib.request.Request(self.url, data=data, headers={"Content-Type": "application/json"})
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    body = json.loads(resp.read().decode())
                rewards = body.get("rewards") if isinstance(body, dict) else None
                if not isinstance(rewards, list) or len(rewards) != n:
                    got = "no 'rewards' list" if not isinstance(rewards, list) else f"{len(rewards)} scores"
                    raise RemoteVerifierError(
                        f"verifier server {self.url} returned {got} for {n} candidates; it must answer "
                        '{"rewards": [one float per action]}'
                    )
                return [float(r) for r in rewards]
            except RemoteVerifierError:
                raise
            except (urllib.error.URLError, TimeoutError, OSError, ValueError) as e:
                last = e
                if attempt < self.retries:
                    time.sleep(min(0.2 * 2**attempt, 1.0))
        raise RemoteVerifierError(
            f"verifier server {self.url} unreachable or too slow after {self.retries + 1} tries "
            f"(timeout {self.timeout}s): {type(last).__name__}: {last}. Start the server, raise "
            "--policy.verifier.remote_timeout_s, or set --policy.verifier.fallback=critic."
        ) from last

    def score(self, inp: VerifierInput) -> Tensor:
        b, p, s = inp.actions.shape[:3]
        try:
            out = []
            for i in range(b):
                acts = inp.actions[i].reshape(p * s, *inp.actions.shape[3:])
                acts = acts[:, 0] if self.action_format == "first" else acts.flatten(1)
                payload: dict[str, Any] = {"instruction": inp.prompts[i][0], "action": acts.cpu().tolist()}
                key = self.image_key or next((k for k in inp.observation if k.startswith("observation.images.")), None)
                if key is not None:
                    payload["image"] = _png_b64(inp.observation[key][i])
                out.append(self._post(payload, p * s))
            return torch.tensor(out, device=inp.actions.device).reshape(b, p, s)
        except RemoteVerifierError as e:
            if self.fallback is None:
                raise
            logging.getLogger(__name__).warning(
                "remote verifier failed (%s); falling back to %s", e, self.fallback.name
            )
            return self.fallback.score(inp)


class ContrastiveVerifier(Verifier):
    """cos(image + instruction, executed history + candidate) of a trained
    :class:`~lerobot_rl2.heads.contrastive.ContrastiveVerifierModel`. Every candidate of an observation is scored
    against
    one reference text, the observation's current instruction (``prompts[i][0]``), as CoVer's selection embeds one
    text per observation: scored against its own rephrase, a prompt group whose *text* embeds closer to the
    actions would win the group mean whatever its actions are."""

    name = "contrastive"

    def __init__(self, model: Any, camera: str):
        self.model, self.camera = model, camera

    @torch.no_grad()
    def score(self, inp: VerifierInput) -> Tensor:
        if self.camera not in inp.observation:
            have = sorted(k for k in inp.observation if k.startswith("observation.images"))
            raise KeyError(f"the contrastive verifier reads {self.camera!r}, the observation has {have}; set "
                           "--policy.verifier.camera")  # fmt: skip
        b, p, s = inp.actions.shape[:3]
        dev = next(self.model.parameters()).device
        img = inp.observation[self.camera].to(dev)
        obs = self.model.embed_observation(img, [ps[0] for ps in inp.prompts])  # (B, D): one text per observation
        hist = None if inp.history is None else inp.history.to(dev).repeat_interleave(p * s, 0)
        act = self.model.embed_actions(hist, inp.actions.reshape(b * p * s, *inp.actions.shape[3:]).to(dev))
        return (obs.reshape(b, 1, 1, -1) * act.reshape(b, p, s, -1)).sum(-1)


def make_verifier(cfg: VerifierConfig, steering_head: Any, horizon: int, action_dims: int,
                  contrastive_model: Any = None) -> Verifier:  # fmt: skip
    if cfg.type == "contrastive":
        return ContrastiveVerifier(contrastive_model, cfg.camera)
    if cfg.type == "critic":
        return CriticVerifier(steering_head, horizon, action_dims)
    if cfg.type == "random":
        return RandomVerifier()
    if cfg.type == "oracle":
        return OracleVerifier()
    if cfg.type == "remote":
        fallback = make_verifier(VerifierConfig(type=cfg.fallback), steering_head, horizon, action_dims) if (
            cfg.fallback) else None  # fmt: skip
        return RemoteVerifier(cfg, fallback=fallback)
    raise NotImplementedError(f"--policy.verifier.type={cfg.type} is not available")

"""OpenVLA adapter: autoregressive action tokens → continuous action candidates and a latent.

OpenVLA (``openvla/openvla-7b``) is a Prismatic VLM served as ``transformers`` *remote code*; it predicts
an action as ``action_dim`` tokens taken from the **last 256 ids of the vocabulary**. This module is
written against that interface, not against the remote code, so it runs on any ``transformers``
image-text-to-text model:

* :class:`ActionTokenizer` — OpenVLA's 256-bin discretization of normalized actions in [−1, 1]
  (bin edges ``linspace(−1, 1, 256)``, 255 bin centres, ``token = vocab_size − digitize(a)``);
* :class:`ActionNormalizer` — OpenVLA's q01/q99 (un)normalization, with a mask for dims left
  un-normalized (the gripper);
* :class:`OpenVLAAdapter` — ``N`` samples per (image, instruction) with ``generate`` at a temperature
  (generation optionally constrained to the action-token range, so no sample is ever invalid), decoded
  to continuous actions, plus the latent: the last layer's hidden state at the last prompt position,
  i.e. the state right before the first action token is decoded.

Loading the real model goes through :meth:`OpenVLAAdapter.from_pretrained` with ``trust_remote_code=True``
(norm stats read from ``config.norm_stats[unnorm_key]``); tests use a tiny random Llava.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

OPENVLA_PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
OPENVLA_EMPTY_TOKEN_ID = 29871  # OpenVLA's remote code appends this Llama token after "Out:"


class ActionTokenizer:
    """OpenVLA's action discretization over the last ``n_bins`` token ids of a vocabulary."""

    def __init__(self, vocab_size: int, n_bins: int = 256):
        if vocab_size <= n_bins:
            raise ValueError(f"vocab_size={vocab_size} must exceed n_bins={n_bins}")
        self.vocab_size = vocab_size
        self.n_bins = n_bins
        self.bins = np.linspace(-1.0, 1.0, n_bins)
        self.bin_centers = (self.bins[:-1] + self.bins[1:]) / 2.0

    @property
    def token_range(self) -> tuple[int, int]:
        """[low, high) ids that encode actions."""
        return self.vocab_size - self.n_bins, self.vocab_size

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """Normalized actions in [−1, 1] → token ids (same shape)."""
        discretized = np.digitize(np.clip(actions, -1.0, 1.0), self.bins)
        return (self.vocab_size - discretized).astype(np.int64)

    def decode(self, token_ids: np.ndarray) -> np.ndarray:
        """Token ids → normalized actions (bin centres)."""
        discretized = self.vocab_size - np.asarray(token_ids)
        discretized = np.clip(discretized - 1, 0, self.bin_centers.shape[0] - 1)
        return self.bin_centers[discretized]


@dataclass
class ActionNormalizer:
    """OpenVLA's q01/q99 normalization; ``mask[i] = False`` leaves dim i as is (e.g. the gripper)."""

    q01: np.ndarray
    q99: np.ndarray
    mask: np.ndarray

    @classmethod
    def from_stats(cls, stats: dict[str, Any]) -> ActionNormalizer:
        q01 = np.asarray(stats["q01"], dtype=np.float64)
        q99 = np.asarray(stats["q99"], dtype=np.float64)
        mask = np.asarray(stats.get("mask", np.ones_like(q01, dtype=bool)), dtype=bool)
        return cls(q01=q01, q99=q99, mask=mask)

    def normalize(self, actions: np.ndarray) -> np.ndarray:
        scaled = 2.0 * (actions - self.q01) / np.maximum(self.q99 - self.q01, 1e-8) - 1.0
        return np.where(self.mask, np.clip(scaled, -1.0, 1.0), actions)

    def unnormalize(self, normalized: np.ndarray) -> np.ndarray:
        return np.where(self.mask, 0.5 * (normalized + 1.0) * (self.q99 - self.q01) + self.q01, normalized)


@dataclass
class OpenVLASample:
    """``actions`` / ``actions_norm``: (B, N, action_dim); ``token_ids``: (B, N, action_dim);
    ``latent``: (B, hidden) — one per (image, instruction), shared by its N samples."""

    actions: np.ndarray
    actions_norm: np.ndarray
    token_ids: np.ndarray
    latent: Tensor


class _ActionTokensOnly:
    """Logits processor: only action-token ids may be generated."""

    def __init__(self, low: int, high: int):
        self.low, self.high = low, high

    def __call__(self, input_ids: Tensor, scores: Tensor) -> Tensor:
        masked = torch.full_like(scores, float("-inf"))
        masked[:, self.low : self.high] = scores[:, self.low : self.high]
        return masked


class OpenVLAAdapter:
    """N sampled action-token sequences per observation, de-tokenized, plus the pre-decoding latent."""

    def __init__(
        self,
        model: Any,
        processor: Any,
        normalizer: ActionNormalizer,
        action_dim: int = 7,
        n_bins: int = 256,
        prompt_template: str = OPENVLA_PROMPT,
        append_token_id: int | None = None,
        constrain_to_action_tokens: bool = True,
    ):
        self.model = model.eval().requires_grad_(False)
        self.processor = processor
        tokenizer = getattr(processor, "tokenizer", processor)
        tokenizer.padding_side = "left"  # batched generation: every prompt ends at the last position
        # OpenVLA bins the last n_bins ids of the *base* vocabulary (tokenizer.vocab_size, added tokens excluded)
        self.tokenizer = ActionTokenizer(tokenizer.vocab_size, n_bins)
        vocab = model.get_output_embeddings().weight.shape[0]
        if vocab < self.tokenizer.vocab_size:
            raise ValueError(f"model vocabulary {vocab} is smaller than the tokenizer's {self.tokenizer.vocab_size}")
        self.normalizer = normalizer
        self.action_dim = action_dim
        self.prompt_template = prompt_template
        self.append_token_id = append_token_id
        self.constrain = constrain_to_action_tokens

    @classmethod
    def from_pretrained(
        cls,
        path_or_repo: str,
        unnorm_key: str,
        revision: str | None = None,
        device: str = "cpu",
        dtype: torch.dtype = torch.bfloat16,
        **kwargs: Any,
    ) -> OpenVLAAdapter:
        """Load OpenVLA (or a fine-tune, or any image-text-to-text model whose config carries OpenVLA-style
        ``norm_stats``) through ``transformers`` with remote code; ``unnorm_key`` picks the dataset's stats."""
        import transformers
        from transformers import AutoProcessor

        auto = getattr(transformers, "AutoModelForVision2Seq", None) or transformers.AutoModelForImageTextToText
        processor = AutoProcessor.from_pretrained(path_or_repo, trust_remote_code=True, revision=revision)
        model = auto.from_pretrained(path_or_repo, trust_remote_code=True, revision=revision, dtype=dtype).to(device)
        norm_stats = getattr(model.config, "norm_stats", None) or {}
        if unnorm_key not in norm_stats:
            raise KeyError(f"unnorm_key {unnorm_key!r} not in the model's norm_stats {sorted(norm_stats)}")
        stats = norm_stats[unnorm_key]["action"]
        kwargs.setdefault("append_token_id", OPENVLA_EMPTY_TOKEN_ID if model.config.model_type == "openvla" else None)
        return cls(model, processor, ActionNormalizer.from_stats(stats), action_dim=len(stats["q01"]), **kwargs)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _inputs(self, images: list[Any], instructions: list[str]) -> dict[str, Tensor]:
        prompts = [self.prompt_template.format(instruction=i.lower().rstrip(".")) for i in instructions]
        inputs = self.processor(text=prompts, images=images, return_tensors="pt", padding=True)
        if self.append_token_id is not None:
            ids = inputs["input_ids"]
            if not torch.all(ids[:, -1] == self.append_token_id):
                extra = torch.full((ids.shape[0], 1), self.append_token_id, dtype=ids.dtype)
                inputs["input_ids"] = torch.cat([ids, extra], dim=1)
                inputs["attention_mask"] = torch.cat([inputs["attention_mask"], torch.ones_like(extra)], dim=1)
        dtype = next(self.model.parameters()).dtype
        return {
            k: (v.to(self.device, dtype) if v.is_floating_point() else v.to(self.device)) for k, v in inputs.items()
        }

    @torch.no_grad()
    def latent(self, images: list[Any], instructions: list[str]) -> Tensor:
        """(B, hidden): last-layer hidden state at the last prompt position (before any action token)."""
        inputs = self._inputs(images, instructions)
        position_ids = (inputs["attention_mask"].long().cumsum(-1) - 1).clamp(min=0)  # as generate() does
        out = self.model(**inputs, position_ids=position_ids, output_hidden_states=True)
        return out.hidden_states[-1][:, -1].float()

    @torch.no_grad()
    def sample(
        self,
        images: list[Any],
        instructions: list[str],
        num_samples: int,
        temperature: float = 1.0,
        generator_seed: int | None = None,
    ) -> OpenVLASample:
        """``num_samples`` action candidates per (image, instruction), in robot units and normalized."""
        from transformers import LogitsProcessorList

        if generator_seed is not None:
            torch.manual_seed(generator_seed)
        inputs = self._inputs(images, instructions)
        b = inputs["input_ids"].shape[0]
        processors = LogitsProcessorList([_ActionTokensOnly(*self.tokenizer.token_range)] if self.constrain else [])
        greedy = temperature <= 0
        n_gen = 1 if greedy else num_samples  # greedy decoding: one sequence, repeated
        gen = self.model.generate(
            **inputs,
            max_new_tokens=self.action_dim,
            min_new_tokens=self.action_dim,
            do_sample=not greedy,
            temperature=None if greedy else temperature,
            top_k=None if greedy else 0,
            top_p=None if greedy else 1.0,
            num_return_sequences=n_gen,
            logits_processor=processors,
            output_hidden_states=True,
            return_dict_in_generate=True,
            pad_token_id=getattr(self.processor.tokenizer, "pad_token_id", None),
        )
        new_tokens = gen.sequences[:, -self.action_dim :].cpu().numpy().reshape(b, n_gen, self.action_dim)
        if greedy:
            new_tokens = np.repeat(new_tokens, num_samples, axis=1)
        # hidden_states[0]: the prompt forward, one tensor per layer, rows = b * n_gen (interleaved)
        prompt_hidden = gen.hidden_states[0][-1][:, -1].float()
        latent = prompt_hidden.reshape(b, n_gen, -1)[:, 0]
        norm = self.tokenizer.decode(new_tokens)
        actions = self.normalizer.unnormalize(norm)
        shape = (b, num_samples, self.action_dim)
        return OpenVLASample(
            actions=actions.reshape(shape), actions_norm=norm.reshape(shape), token_ids=new_tokens.reshape(shape),
            latent=latent,
        )  # fmt: skip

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

:class:`OpenVLABase` is the frozen base as :class:`~lerobot_rl2.modeling_rl2.RL2Policy` uses it — LeRobot
observation batches in, candidates (robot units) and latents out, OpenVLA-space (un)normalization in torch —
and :class:`OpenVLAExtractor` gives the steering head's training latents from it.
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
        model, info = auto.from_pretrained(
            path_or_repo, trust_remote_code=True, revision=revision, dtype=dtype, output_loading_info=True
        )
        bad = [*info.get("missing_keys", []), *[str(k) for k in info.get("mismatched_keys", [])]]
        if bad:  # transformers would initialise these randomly, with only a warning
            raise FileNotFoundError(
                f"OpenVLA checkpoint {path_or_repo!r} does not hold every weight of its model ({len(bad)} missing or "
                f"mismatched, e.g. {bad[:3]}); refusing to run a partly random VLA. Re-download or re-save it."
            )
        model = model.to(device)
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


# --------------------------------------------------------------------------- the base inside RL2Policy
def _to_uint8_hwc(images: Tensor) -> list[np.ndarray]:
    """(B, 3, H, W) float in [0, 1] (LeRobot's env / dataset convention) or uint8 → list of (H, W, 3) uint8."""
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"OpenVLA expects camera frames shaped (B, 3, H, W), got {tuple(images.shape)}")
    x = images.detach().cpu()
    if x.is_floating_point():
        x = (x.clamp(0, 1) * 255).round()
    return list(x.to(torch.uint8).permute(0, 2, 3, 1).numpy())


class OpenVLABase:
    """A frozen OpenVLA-style base for RL²: one camera + instruction per row, ``action_dim`` actions per step."""

    chunk_size = 1  # one action per forward pass

    def __init__(self, adapter: OpenVLAAdapter, image_key: str, base_dir: Any = None, stats: dict | None = None):
        self.adapter = adapter
        self.image_key = image_key
        self.base_dir = base_dir
        n = adapter.normalizer
        self._q01 = torch.as_tensor(n.q01, dtype=torch.float32)
        self._q99 = torch.as_tensor(n.q99, dtype=torch.float32)
        self._mask = torch.as_tensor(n.mask, dtype=torch.bool)
        stats = stats or {}
        self.low = torch.as_tensor(stats.get("min", n.q01), dtype=torch.float32)
        self.high = torch.as_tensor(stats.get("max", n.q99), dtype=torch.float32)

    @classmethod
    def load(cls, base_dir: Any, cfg: Any, visual_keys: list[str], device: str | None = None) -> OpenVLABase:
        """Load from a local directory with ``cfg`` an :class:`~lerobot_rl2.configuration_rl2.OpenVLAConfig`;
        ``visual_keys``: the camera features the dataset / env provides."""
        import json
        from pathlib import Path

        raw = json.loads((Path(base_dir) / "config.json").read_text())
        keys = sorted(raw.get("norm_stats") or {})
        key = cfg.unnorm_key
        if key is None:
            if len(keys) != 1:
                raise ValueError(
                    f"The OpenVLA checkpoint {str(base_dir)!r} has norm_stats for {keys}: choose the dataset's with "
                    "--policy.openvla.unnorm_key=<key>."
                )
            key = keys[0]
        if not visual_keys:
            raise ValueError("OpenVLA needs a camera: the dataset / env provides no visual observation feature.")
        image_key = cfg.image_key or visual_keys[0]
        if image_key not in visual_keys:
            raise ValueError(f"--policy.openvla.image_key={image_key!r} is not a camera here; cameras: {visual_keys}")
        device = device or "cpu"
        dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}.get(
            cfg.dtype, torch.bfloat16 if str(device).startswith("cuda") else torch.float32
        )
        adapter = OpenVLAAdapter.from_pretrained(str(base_dir), unnorm_key=key, device=device, dtype=dtype,
                                                 prompt_template=cfg.prompt_template or OPENVLA_PROMPT)  # fmt: skip
        image_token = getattr(adapter.processor, "image_token", None)
        generic = raw.get("model_type") != "openvla" and cfg.prompt_template is None
        if generic and image_token and image_token not in adapter.prompt_template:  # place the image token
            adapter.prompt_template = image_token + adapter.prompt_template
        return cls(adapter, image_key, base_dir, stats=raw["norm_stats"][key]["action"])

    # ------------------------------------------------------------------------------------------ sizes
    @property
    def action_dim(self) -> int:
        return self.adapter.action_dim

    @property
    def latent_dim(self) -> int:
        return self.adapter.model.get_output_embeddings().weight.shape[1]

    @property
    def gripper_dim(self) -> int | None:
        """The one dim OpenVLA leaves un-normalized (its gripper), if there is exactly one."""
        free = (~self._mask).nonzero().flatten().tolist()
        return free[0] if len(free) == 1 else None

    # ---------------------------------------------------------------------------------------- actions
    def normalize(self, actions: Tensor) -> Tensor:
        """Robot units → OpenVLA's space ([-1, 1] by q01/q99 on masked dims, the rest as is)."""
        q01, q99, mask = (t.to(actions.device) for t in (self._q01, self._q99, self._mask))
        scaled = (2 * (actions - q01) / (q99 - q01).clamp(min=1e-8) - 1).clamp(-1, 1)
        return torch.where(mask, scaled, actions)

    def unnormalize(self, actions_norm: Tensor) -> Tensor:
        q01, q99, mask = (t.to(actions_norm.device) for t in (self._q01, self._q99, self._mask))
        return torch.where(mask, 0.5 * (actions_norm + 1) * (q99 - q01) + q01, actions_norm)

    def clip(self, actions: Tensor) -> Tensor:
        """Clip to the dataset's action bounds (min/max of its norm_stats, else q01/q99)."""
        return torch.maximum(torch.minimum(actions, self.high.to(actions.device)), self.low.to(actions.device))

    # ------------------------------------------------------------------------------------ inference
    def _rows(self, batch: dict[str, Any], prompts: list[list[str]]) -> tuple[list[np.ndarray], list[str]]:
        if self.image_key not in batch:
            raise KeyError(f"OpenVLA reads camera {self.image_key!r}, which this batch lacks ({sorted(batch)})")
        images = _to_uint8_hwc(batch[self.image_key])
        if len(images) != len(prompts):
            raise ValueError(f"{len(prompts)} prompt lists for {len(images)} observations")
        rows = [(img, pr) for img, ps in zip(images, prompts, strict=True) for pr in ps]
        return [r[0] for r in rows], [r[1] for r in rows]

    def latents(self, batch: dict[str, Any], prompts: list[list[str]]) -> Tensor:
        """(B, P, D): the last layer's hidden state right before the first action token, per prompt."""
        images, instructions = self._rows(batch, prompts)
        return self.adapter.latent(images, instructions).reshape(len(prompts), len(prompts[0]), -1)

    def sample(self, batch: dict[str, Any], prompts: list[list[str]], n: int, temperature: float) -> Tensor:
        """(B, P, n, action_dim) candidates in robot units (``temperature`` 0: greedy decoding)."""
        images, instructions = self._rows(batch, prompts)
        out = self.adapter.sample(images, instructions, n, temperature=temperature)
        return torch.as_tensor(out.actions, dtype=torch.float32).reshape(len(prompts), len(prompts[0]), n, -1)

    # ------------------------------------------------------------------------- nn.Module-like plumbing
    def eval(self) -> OpenVLABase:
        self.adapter.model.eval()
        return self

    def reset(self) -> None:
        """Stateless between steps."""

    def _apply(self, fn: Any, recurse: bool = True) -> OpenVLABase:
        self.adapter.model._apply(fn, recurse)
        return self


class OpenVLAExtractor:
    """Frames → latent for training the steering head on an OpenVLA base (``--policy.latent_source=base``). The
    latent is deterministic (no sampling), so every epoch sees the same values; the base's own action is not
    needed for training and is not decoded (``None``, where :class:`~lerobot_rl2.data.extraction.LatentExtractor`
    returns its chunk)."""

    def __init__(self, base: OpenVLABase):
        self.base = base
        self.latent_dim = base.latent_dim

    def feature_dim(self, cfg: Any = None) -> int:
        return self.latent_dim  # one latent per step: no token / denoising-step aggregation

    @torch.no_grad()
    def __call__(self, batch: dict[str, Any], indices: Any = None) -> tuple[Tensor, None]:
        tasks = batch["task"]
        prompts = [[t] for t in ([tasks] if isinstance(tasks, str) else tasks)]
        return self.base.latents(batch, prompts)[:, 0].float(), None

"""Tiny, offline instances of LeRobot's own base VLAs: ``PI0Policy``, ``PI05Policy`` and ``SmolVLAPolicy``.

Tests, benchmarks and the demo need real base VLAs but cannot download anything. This module builds
LeRobot 0.6.1's *own* classes at small sizes, with no network:

* **Tokenizer** — a byte-level BPE trained in code on robot-instruction text (``build_tokenizer``, in
  :mod:`lerobot_rl2.bases.tiny_vlm` with the other ``transformers``-level parts); every string tokenizes (no
  unknown tokens), ids stay below the tiny vocabulary.
* **pi0 / pi0.5** — their Gemma / SigLIP sizes are hard-coded in LeRobot (``get_gemma_config`` and
  ``PaliGemmaWithExpertModel``). :func:`tiny_pi_sizes` is a context manager that swaps those module
  globals for the duration of construction only (nothing leaks after the ``with`` block). The sizes are
  written to ``rl2_tiny_vla.json`` next to ``config.json``; :func:`lerobot_rl2.bases.loading.load_base_policy`
  re-applies them when it loads such a directory, so the tiny base reloads exactly like a real checkpoint.
  The processors' PaliGemma tokenizer (a gated Hub repo) is replaced by the local tokenizer directory.
* **SmolVLA** — configurable through ``vlm_model_name``: we write a local SmolVLM-style directory
  (``config.json`` + processor + tokenizer) and point SmolVLA at it. No patching.

Every base is saved with ``save_pretrained`` plus its pre/post-processor pipelines, i.e. the exact layout
of a checkpoint on the Hub. Example::

    from lerobot_rl2.bases.tiny import make_tiny_base
    path = make_tiny_base("pi0", "outputs/tiny_pi0")   # saved, random weights (seeded)
    # --policy.base_policy_path=outputs/tiny_pi0
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_rl2.bases.tiny_vlm import build_tiny_llava, build_tokenizer, write_smolvlm_dir

TINY_SPEC_FILENAME = "rl2_tiny_vla.json"
TOKENIZER_SUBDIR = "tokenizer"
VLM_SUBDIR = "vlm"
SUPPORTED_KINDS = ("pi0", "pi05", "smolvla")

_PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


# --------------------------------------------------------------------------------------------- sizes
@dataclass
class GemmaSizes:
    """One Gemma transformer's sizes (the fields of LeRobot's ``GemmaConfig``)."""

    width: int = 64
    depth: int = 2
    mlp_dim: int = 128
    num_heads: int = 8  # LeRobot's pi0/pi05 attention reshape assumes 8 heads
    num_kv_heads: int = 1
    head_dim: int = 16


@dataclass
class VisionSizes:
    """SigLIP (pi0/pi05) or SmolVLM vision tower sizes."""

    hidden_size: int = 32
    intermediate_size: int = 64
    num_hidden_layers: int = 1
    num_attention_heads: int = 2
    patch_size: int = 8


@dataclass
class TinyVLASpec:
    """Everything needed to rebuild a tiny base's architecture; saved as ``rl2_tiny_vla.json``."""

    kind: str = "pi0"
    vlm: GemmaSizes = field(default_factory=GemmaSizes)
    expert: GemmaSizes = field(default_factory=GemmaSizes)
    vision: VisionSizes = field(default_factory=VisionSizes)
    vocab_size: int = 1024

    def __post_init__(self) -> None:
        if self.kind not in SUPPORTED_KINDS:
            raise ValueError(f"Unknown tiny base kind {self.kind!r}; choose one of {SUPPORTED_KINDS}.")
        if self.kind in ("pi0", "pi05") and (self.vlm.num_heads != 8 or self.expert.num_heads != 8):
            raise ValueError("LeRobot's pi0/pi05 attention code assumes num_heads == 8 for both transformers.")
        if self.kind in ("pi0", "pi05") and self.vlm.head_dim != self.expert.head_dim:
            raise ValueError("pi0/pi05 share attention between VLM and expert: head_dim must match.")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TinyVLASpec:
        return cls(
            kind=d["kind"],
            vlm=GemmaSizes(**d.get("vlm", {})),
            expert=GemmaSizes(**d.get("expert", {})),
            vision=VisionSizes(**d.get("vision", {})),
            vocab_size=int(d.get("vocab_size", 1024)),
        )

    def save(self, directory: str | Path) -> None:
        (Path(directory) / TINY_SPEC_FILENAME).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, directory: str | Path) -> TinyVLASpec | None:
        f = Path(directory) / TINY_SPEC_FILENAME
        return cls.from_dict(json.loads(f.read_text())) if f.is_file() else None


def pi0_proportioned_spec(kind: str = "pi0", depth: int = 2) -> TinyVLASpec:
    """A pi0-*proportioned* base for benchmarks: real pi0 widths (Gemma-2B VLM 2048, Gemma-300M expert
    1024, head_dim 256, SigLIP so400m width 1152) but only ``depth`` layers, so it fits a CPU."""
    return TinyVLASpec(
        kind=kind,
        vlm=GemmaSizes(width=2048, depth=depth, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256),
        expert=GemmaSizes(width=1024, depth=depth, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
        vision=VisionSizes(
            hidden_size=1152, intermediate_size=4304, num_hidden_layers=depth, num_attention_heads=16, patch_size=14
        ),
        vocab_size=1024,
    )


def full_size_spec(kind: str = "pi0") -> TinyVLASpec:
    """pi0 / pi0.5 at their real sizes (random weights): PaliGemma's Gemma-2B (18 layers) and SigLIP so400m (27
    layers) with its 257,152-token embedding, the Gemma-300M action expert (18 layers); what ``lerobot/pi0_base`` and
    ``lerobot/pi05_base`` hold, about 3.5 B parameters."""
    spec = pi0_proportioned_spec(kind, depth=18)
    spec.vision.num_hidden_layers = 27
    spec.vocab_size = 257152
    return spec


# ------------------------------------------------------------------------------ pi0 / pi05 patching
def _pi_modules():
    from lerobot.policies.pi0 import modeling_pi0, processor_pi0
    from lerobot.policies.pi05 import modeling_pi05, processor_pi05

    return [(modeling_pi0, processor_pi0), (modeling_pi05, processor_pi05)]


@contextlib.contextmanager
def tiny_pi_sizes(spec: TinyVLASpec, tokenizer_dir: str | Path | None = None) -> Iterator[None]:
    """Construct LeRobot pi0/pi05 at ``spec``'s sizes inside this block (patches restored on exit).

    Patched, in both ``modeling_pi0`` and ``modeling_pi05``: ``get_gemma_config`` (VLM / expert sizes by
    variant name), ``PaliGemmaForConditionalGenerationWithPiGemma`` (SigLIP sizes, vocabulary) and
    ``PiGemmaForCausalLM`` (expert vocabulary). With ``tokenizer_dir``, the processors' hard-coded
    PaliGemma tokenizer is replaced by that local directory (what gets saved in the pipeline JSON).
    """
    saved: list[tuple[Any, str, Any]] = []

    def patch(module: Any, name: str, value: Any) -> None:
        saved.append((module, name, getattr(module, name)))
        setattr(module, name, value)

    try:
        for modeling, processor in _pi_modules():
            gemma_cls = modeling.GemmaConfig
            orig_paligemma = modeling.PaliGemmaForConditionalGenerationWithPiGemma
            orig_expert = modeling.PiGemmaForCausalLM

            def get_gemma_config(variant: str, _cls=gemma_cls) -> Any:
                sizes = spec.vlm if variant == "gemma_2b" else spec.expert
                return _cls(**dataclasses.asdict(sizes))

            def paligemma(config: Any, _orig=orig_paligemma) -> Any:
                vc = config.vision_config
                for k, v in dataclasses.asdict(spec.vision).items():
                    setattr(vc, k, v)
                vc.projection_dim = config.text_config.hidden_size
                config.text_config.vocab_size = spec.vocab_size
                config._vocab_size = spec.vocab_size
                config.image_token_index = spec.vocab_size - 1
                return _orig(config=config)

            def expert(config: Any, _orig=orig_expert) -> Any:
                config.vocab_size = spec.vocab_size
                return _orig(config=config)

            patch(modeling, "get_gemma_config", get_gemma_config)
            patch(modeling, "PaliGemmaForConditionalGenerationWithPiGemma", paligemma)
            patch(modeling, "PiGemmaForCausalLM", expert)
            if tokenizer_dir is not None:
                orig_step = processor.TokenizerProcessorStep

                def tokenizer_step(*args: Any, _orig=orig_step, **kwargs: Any) -> Any:
                    if kwargs.get("tokenizer_name") == _PALIGEMMA_TOKENIZER:
                        kwargs["tokenizer_name"] = str(tokenizer_dir)
                    return _orig(*args, **kwargs)

                patch(processor, "TokenizerProcessorStep", tokenizer_step)
        yield
    finally:
        for module, name, value in reversed(saved):
            setattr(module, name, value)


# ----------------------------------------------------------------------------------------- builder
def default_features(
    state_dim: int = 7, action_dim: int = 7, cameras: tuple[str, ...] = ("front", "wrist"), image_hw=(32, 32)
) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    """Input/output features like our PiperX sim's: ``observation.state`` (joints + gripper), one image
    per camera (C, H, W) and a joint-target ``action``."""
    inputs = {f"{OBS_IMAGES}.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *image_hw)) for c in cameras}
    inputs[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    outputs = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    return inputs, outputs


def unit_stats(features: dict[str, PolicyFeature]) -> dict[str, dict[str, torch.Tensor]]:
    """Neutral normalization stats (mean 0, std 1, min/q01 −1, max/q99 1) for every non-visual feature."""
    stats: dict[str, dict[str, torch.Tensor]] = {}
    for key, ft in features.items():
        if ft.type is FeatureType.VISUAL:
            continue
        z, o = torch.zeros(ft.shape), torch.ones(ft.shape)
        stats[key] = {"mean": z, "std": o, "min": -o, "max": o, "q01": -o, "q99": o, "q10": -o, "q90": o}
    return stats


def default_spec(kind: str) -> TinyVLASpec:
    """The smallest sizes that exercise every code path (~0.5 M parameters)."""
    if kind == "smolvla":
        return TinyVLASpec(
            kind="smolvla",
            vlm=GemmaSizes(width=64, depth=4, mlp_dim=128, num_heads=4, num_kv_heads=2, head_dim=16),
            vision=VisionSizes(
                hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, patch_size=16
            ),
            vocab_size=1024,
        )
    return TinyVLASpec(kind=kind)


def _features_or_default(
    input_features: dict[str, PolicyFeature] | None, output_features: dict[str, PolicyFeature] | None
) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    """The given features, each empty or missing one replaced by :func:`default_features`' (when either is None)."""
    if input_features is None or output_features is None:
        inputs, outputs = default_features()
        input_features = input_features or inputs
        output_features = output_features or outputs
    return input_features, output_features


def _image_hw_and_max_dim(
    input_features: dict[str, PolicyFeature], output_features: dict[str, PolicyFeature]
) -> tuple[tuple[int, ...], int]:
    """The cameras' common (H, W) (default 32 x 32 without cameras) and the padded state / action dim (>= 8)."""
    image_shapes = {ft.shape for ft in input_features.values() if ft.type is FeatureType.VISUAL}
    if len(image_shapes) > 1:
        raise ValueError(f"all cameras must share one image shape, got {image_shapes}")
    image_hw = next(iter(image_shapes))[1:] if image_shapes else (32, 32)
    state_dim = input_features[OBS_STATE].shape[0] if OBS_STATE in input_features else 0
    action_dim = output_features[ACTION].shape[0]
    return image_hw, max(8, state_dim, action_dim)


def _build_smolvla(spec: TinyVLASpec, work_dir: Path, image_hw: tuple[int, ...], num_steps: int, fields: dict):
    """A ``SmolVLAPolicy`` over a SmolVLM dir written to ``work_dir``; ``fields``: the rest of its config."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    vlm_dir = write_smolvlm_dir(work_dir / VLM_SUBDIR, spec, image_size=image_hw[0])
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm_dir.resolve()),
        load_vlm_weights=False,
        resize_imgs_with_padding=tuple(image_hw),
        num_steps=num_steps,
        freeze_vision_encoder=False,
        train_expert_only=False,
        **fields,
    )
    return SmolVLAPolicy(cfg)


def _build_pi(spec: TinyVLASpec, work_dir: Path, image_hw: tuple[int, ...], num_steps: int, fields: dict):
    """A ``PI0Policy`` / ``PI05Policy`` (``spec.kind``) at ``spec``'s sizes, its tokenizer written to ``work_dir``;
    ``fields``: the rest of its config."""
    build_tokenizer(work_dir / TOKENIZER_SUBDIR, spec.vocab_size)
    if spec.kind == "pi0":
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Cfg
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy as Policy
    else:
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as Cfg
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy as Policy
    cfg = Cfg(image_resolution=tuple(image_hw), num_inference_steps=num_steps, **fields)
    with tiny_pi_sizes(spec):
        return Policy(cfg)


def build_tiny_policy(
    kind: str,
    work_dir: str | Path,
    *,
    spec: TinyVLASpec | None = None,
    input_features: dict[str, PolicyFeature] | None = None,
    output_features: dict[str, PolicyFeature] | None = None,
    chunk_size: int = 10,
    n_action_steps: int | None = None,
    num_steps: int = 4,
    device: str = "cpu",
    seed: int = 0,
    **config_overrides: Any,
):
    """Construct a randomly initialised tiny ``PI0Policy`` / ``PI05Policy`` / ``SmolVLAPolicy`` (seeded).

    ``work_dir`` receives the tokenizer (pi) or SmolVLM dir (smolvla) the policy and its processors
    refer to. Returns ``(policy, spec)``. Extra keyword arguments override fields of the LeRobot config.
    """
    spec = spec or default_spec(kind)
    if spec.kind != kind:
        raise ValueError(f"spec.kind={spec.kind!r} does not match kind={kind!r}")
    input_features, output_features = _features_or_default(input_features, output_features)
    image_hw, max_dim = _image_hw_and_max_dim(input_features, output_features)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    common = dict(
        device=device,
        input_features=input_features,
        output_features=output_features,
        chunk_size=chunk_size,
        n_action_steps=n_action_steps or chunk_size,
        max_state_dim=max_dim,
        max_action_dim=max_dim,
        tokenizer_max_length=32,
        push_to_hub=False,
    )
    torch.manual_seed(seed)
    build = _build_smolvla if kind == "smolvla" else _build_pi
    return build(spec, work_dir, image_hw, num_steps, {**common, **config_overrides}), spec


def make_tiny_base(
    kind: str,
    save_dir: str | Path,
    *,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    **kwargs: Any,
) -> Path:
    """Build a tiny base and save it like a Hub checkpoint: ``config.json``, ``model.safetensors``,
    ``policy_{pre,post}processor*.json/.safetensors``, ``rl2_tiny_vla.json`` and the tokenizer / VLM dir.

    ``dataset_stats`` feeds the normalizer steps (default: :func:`unit_stats`). Returns ``save_dir``.
    """
    from lerobot.policies.factory import make_pre_post_processors

    save_dir = Path(save_dir).resolve()
    policy, spec = build_tiny_policy(kind, save_dir, **kwargs)
    stats = dataset_stats or unit_stats({**policy.config.input_features, **policy.config.output_features})
    tokenizer_dir = save_dir / TOKENIZER_SUBDIR if kind in ("pi0", "pi05") else None
    with tiny_pi_sizes(spec, tokenizer_dir=tokenizer_dir):
        pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    policy.save_pretrained(save_dir)
    pre.save_pretrained(save_dir)
    post.save_pretrained(save_dir)
    spec.save(save_dir)
    return save_dir


# ------------------------------------------------------------------------ tiny OpenVLA-style base
def piperx_action_stats(variant: str = "piper") -> dict[str, list]:
    """OpenVLA-style action ``norm_stats`` for our sim's arm: the joint limits and the gripper opening (0 … stroke,
    m) as q01/q99 = min/max. Every dim is normalized: OpenVLA leaves its 0/1 gripper raw, but a 7 cm stroke would
    then span only ~9 of the 256 bins (set ``--policy.sampling.gripper_dim=6`` for the Gaussian binarization)."""
    from lerobot_rl2.sim.scene import GRIPPER_STROKE, JOINT_LIMITS

    lim = JOINT_LIMITS[variant].tolist()
    low, high = [j[0] for j in lim] + [0.0], [j[1] for j in lim] + [GRIPPER_STROKE]
    return {"q01": low, "q99": high, "min": low, "max": high, "mask": [True] * (len(lim) + 1)}


def make_tiny_openvla(save_dir: str | Path, action_stats: dict[str, list] | None = None, unnorm_key: str = "piperx",
                      image_size: int = 32, seed: int = 0) -> Path:  # fmt: skip
    """Save a tiny random OpenVLA-style base (:func:`build_tiny_llava` + ``norm_stats[unnorm_key]``, default: our
    sim's arm) as ``--policy.base_policy_path`` takes it. Returns ``save_dir``."""
    save_dir = Path(save_dir).resolve()
    model, processor = build_tiny_llava(None, image_size=image_size, seed=seed)
    model.config.norm_stats = {unnorm_key: {"action": action_stats or piperx_action_stats()}}
    model.save_pretrained(save_dir)
    processor.save_pretrained(save_dir)
    return save_dir

"""The frozen base VLA behind an rl2 policy, one interface for every kind (:class:`FrozenVLA`).

:func:`load_vla` is the one place that tells the kinds apart: a LeRobot flow-matching checkpoint (pi0, pi0.5,
SmolVLA: :class:`FlowVLA`, with its own saved processors) or an autoregressive OpenVLA-style one
(:class:`AutoregressiveVLA`). Each gives the policy what it needs and nothing else: the features it consumes, the
latents the heads train on (``extractor``), the dataset's actions in its normalized space, its own plain action
chunk, and the planner's candidate generator (composition or Gaussian perturbation).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION
from torch import Tensor

from lerobot_rl2.bases.loading import OPENVLA, base_kind, load_base_policy, load_base_processors
from lerobot_rl2.configuration_rl2 import RL2Config


class FrozenVLA:
    """What an rl2 policy asks of its base. ``model`` is the wrapped model (a LeRobot policy or an
    :class:`~lerobot_rl2.bases.openvla.OpenVLABase`), ``kind`` its type (``pi0``, ``pi05``, ``smolvla``,
    ``openvla``), ``extractor`` maps training frames to latents (``latent_dim``, ``feature_dim(cfg)``)."""

    kind: str
    model: Any
    directory: Path
    extractor: Any
    action_dim: int
    autoregressive: bool = False
    # why a dataset without rl2.* latent columns cannot train this base's heads, and what to do
    missing_latents_hint: str = ""

    def normalized_actions(self, batch: dict[str, Any]) -> Tensor:
        """The batch's action chunk (B, chunk, A) in the base's normalized space."""
        raise NotImplementedError

    def vanilla_chunk(self, batch: dict[str, Any], noise: Tensor | None) -> Tensor | None:
        """The base's own action chunk for ``--policy.mode=vanilla``, or None where the planner must run."""
        return None

    def generator(self, config: RL2Config, steering: Any) -> Any:
        """The planner's candidate generator for this base (:mod:`lerobot_rl2.inference`)."""
        raise NotImplementedError

    def reset(self) -> None:
        self.model.reset()

    def apply(self, fn: Any, recurse: bool = True) -> None:
        """``nn.Module._apply`` on the frozen model (``.to(device)``, ``.double()``)."""
        self.model._apply(fn, recurse)


class FlowVLA(FrozenVLA):
    """A LeRobot flow-matching base (pi0 / pi05 / smolvla) with its own saved pre/post-processors."""

    def __init__(self, config: RL2Config, from_stored_latents: bool):
        from lerobot_rl2.data.extraction import LatentExtractor

        self.model, self.directory = load_base_policy(config.base_policy_path, config.base_policy_revision,
                                                      device=config.device, dtype=config.base_dtype)  # fmt: skip
        self.pre, self.post = load_base_processors(self.directory)
        self.kind = self.model.config.type
        self.action_dim = self.model.config.output_features[ACTION].shape[0]
        self._bind_features(config, from_stored_latents)
        self.extractor = LatentExtractor(self.model, self.pre, self.post, config.latent)
        self._check_steering_fits(config)
        self.missing_latents_hint = (
            f"Write them with `rl2-extract-latents --base_policy_path={config.base_policy_path} ...`, or train with "
            "--policy.latent_source=base (computes latents on the fly, slower)."
        )

    def _bind_features(self, config: RL2Config, from_stored_latents: bool) -> None:
        """The dataset/env features must be what the base consumes; copy the base's when none are given."""
        base_cfg = self.model.config
        if not config.input_features:
            config.input_features = dict(base_cfg.input_features)
        if not config.output_features:
            config.output_features = dict(base_cfg.output_features)
        for key, ft in base_cfg.input_features.items():
            if key not in config.input_features and ft.type is FeatureType.VISUAL and from_stored_latents:
                # a latents dataset written with --keep_images=false: training never reads the cameras; the
                # checkpoint keeps the base's camera features, which eval / deployment must provide
                config.input_features[key] = ft
                continue
            if key not in config.input_features:
                raise ValueError(
                    f"The base VLA at {str(self.directory)!r} needs input {key!r} {tuple(ft.shape)}, which the "
                    f"dataset/env does not provide (it has {sorted(config.input_features)}). Rename cameras "
                    "with --rename_map / --env.features_map, or use a base trained on these cameras."
                )
            given = config.input_features[key]
            if ft.type is not FeatureType.VISUAL and tuple(given.shape) != tuple(ft.shape):
                raise ValueError(f"Input {key!r} has shape {tuple(given.shape)}, the base expects {tuple(ft.shape)}.")
        base_act = base_cfg.output_features[ACTION].shape
        act = config.output_features.get(ACTION)
        if act is None or tuple(act.shape) != tuple(base_act):
            raise ValueError(
                f"Action dim mismatch: the dataset/env has action {None if act is None else tuple(act.shape)}, "
                f"the base VLA at {str(self.directory)!r} outputs {tuple(base_act)}."
            )

    def _check_steering_fits(self, config: RL2Config) -> None:
        sc, chunk = config.steering, self.model.config.chunk_size
        if sc.action_dims > self.action_dim or sc.horizon > chunk:
            raise ValueError(
                f"--policy.steering covers {sc.horizon} steps x {sc.action_dims} dims, but the base VLA produces "
                f"chunks of {chunk} x {self.action_dim}; lower --policy.steering.horizon / action_dims."
            )

    def normalized_actions(self, batch: dict[str, Any]) -> Tensor:
        return self.pre(dict(batch))[ACTION]

    def normalize_actions(self, actions: Tensor) -> Tensor:
        """Actions in robot units (..., A) → the base's normalized space, by its preprocessor's normalizer (the inverse
        of ``self.post``; identity for a base without one)."""
        from lerobot.processor import NormalizerProcessorStep, TransitionKey, create_transition

        step = next((s for s in self.pre.steps if isinstance(s, NormalizerProcessorStep)), None)
        return actions if step is None else step(create_transition(action=actions))[TransitionKey.ACTION]

    def vanilla_chunk(self, batch: dict[str, Any], noise: Tensor | None) -> Tensor:
        base_batch = self.pre(dict(batch))
        chunk = self.model.predict_action_chunk(base_batch) if noise is None else (
            self.model.predict_action_chunk(base_batch, noise=noise))  # fmt: skip
        return self.post(chunk).to(chunk.device)

    def generator(self, config: RL2Config, steering: Any) -> Any:
        from lerobot_rl2.inference.flow import FlowCandidates

        return FlowCandidates(config, self.extractor.sampler, steering)


class AutoregressiveVLA(FrozenVLA):
    """An autoregressive OpenVLA-style base: one camera + instruction in, one action per step out. The features come
    from the dataset / env (OpenVLA's config has no LeRobot feature spec)."""

    autoregressive = True
    kind = OPENVLA
    missing_latents_hint = (
        "rl2-extract-latents writes them for flow-matching bases only: with an OpenVLA base train with "
        "--policy.latent_source=base (latents computed on the fly)."
    )

    def __init__(self, config: RL2Config, directory: Path):
        from lerobot_rl2.bases.openvla import OpenVLABase, OpenVLAExtractor

        if config.base_dtype != "auto":
            raise ValueError(f"--policy.base_dtype={config.base_dtype} sets a flow base's precision; an OpenVLA base "
                             f"takes --policy.openvla.dtype={config.base_dtype}")  # fmt: skip
        self.directory = directory
        cameras = [k for k, ft in config.input_features.items() if ft.type is FeatureType.VISUAL]
        if not cameras:
            raise ValueError(
                f"The OpenVLA base at {str(directory)!r} needs a camera, and no visual input feature is known: train / "
                "evaluate through lerobot-train / lerobot-eval (they pass the dataset's / env's features), or set "
                "config.input_features."
            )
        self.model = OpenVLABase.load(directory, config.openvla, cameras, device=config.device)
        self.action_dim = a = self.model.action_dim
        act = (config.output_features or {}).get(ACTION)
        if act is None:
            config.output_features = {**(config.output_features or {}), ACTION: PolicyFeature(FeatureType.ACTION, (a,))}
        elif tuple(act.shape) != (a,):
            raise ValueError(
                f"Action dim mismatch: the dataset/env has action {tuple(act.shape)}, the OpenVLA base at "
                f"{str(directory)!r} outputs {a} dims (norm_stats {config.openvla.unnorm_key or 'default'!r})."
            )
        if config.chunk_size != 1 or config.n_action_steps != 1:
            raise ValueError("An OpenVLA base predicts one action per step: use --policy.chunk_size=1 "
                             "--policy.n_action_steps=1 (the defaults for it).")  # fmt: skip
        sc = config.steering
        if sc.horizon != 1 or sc.action_dims != a:
            raise ValueError(
                f"On an OpenVLA base the steering head proposes whole actions: set --policy.steering.horizon=1 "
                f"--policy.steering.action_dims={a} (got {sc.horizon} x {sc.action_dims})."
            )
        self.extractor = OpenVLAExtractor(self.model)

    def normalized_actions(self, batch: dict[str, Any]) -> Tensor:
        return self.model.normalize(batch[ACTION].float())

    def generator(self, config: RL2Config, steering: Any) -> Any:
        from lerobot_rl2.inference.gaussian import GaussianCandidates

        return GaussianCandidates(config, self.model, steering)


def load_vla(config: RL2Config, directory: Path, from_stored_latents: bool = False) -> FrozenVLA:
    """The base VLA of ``config`` (resolved to ``directory``), checked against the config's features, which it
    completes where they are missing. ``from_stored_latents``: training reads rl2.* latent columns (the cameras may
    be absent from the dataset)."""
    if base_kind(directory) == OPENVLA:
        return AutoregressiveVLA(config, directory)
    return FlowVLA(config, from_stored_latents)

"""``RL2Policy``: a frozen base VLA plus RL² heads, as a LeRobot policy (``name = "rl2"``).

The base VLA is loaded from ``config.base_policy_path`` and kept *outside* the ``nn.Module`` registry, so
``model.safetensors`` of an rl2 checkpoint holds only the heads, optimizers and DDP never see the base,
and ``.to(device)`` still reaches it (``_apply`` override). The base's own saved pre/post-processors
(tokenizer, normalization stats, prompt format) run inside this class: the rl2 pipeline around it is
pass-through.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.types import FeatureType
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from .base_loading import load_base_policy, load_base_processors
from .configuration_rl2 import RL2Config

# Modes whose heads/inference loop are implemented in this version.
_IMPLEMENTED_MODES = ("vanilla",)


class RL2Policy(PreTrainedPolicy):
    """RL² around a frozen pi0 / pi0.5 / SmolVLA base (see ``configuration_rl2`` for the options)."""

    config_class = RL2Config
    name = "rl2"

    def __init__(self, config: RL2Config, dataset_stats: dict | None = None, dataset_meta: Any = None, **kwargs: Any):
        super().__init__(config)
        config.require_base()
        if config.mode not in _IMPLEMENTED_MODES:
            raise NotImplementedError(
                f"--policy.mode={config.mode} needs the steering/detector/verifier heads, which this version of "
                f"lerobot_policy_rl2 does not provide yet; available: {', '.join(_IMPLEMENTED_MODES)}."
            )
        base, base_dir = load_base_policy(config.base_policy_path, config.base_policy_revision, device=config.device)
        base_pre, base_post = load_base_processors(base_dir)
        # Plain attributes, not submodules: the frozen base must stay out of state_dict() / parameters().
        object.__setattr__(self, "_base", base)
        object.__setattr__(self, "_base_dir", base_dir)
        object.__setattr__(self, "_base_pre", base_pre)
        object.__setattr__(self, "_base_post", base_post)
        self._check_features_against_base()
        self.reset()

    # ------------------------------------------------------------------------------------- base access
    @property
    def base(self) -> PreTrainedPolicy:
        """The frozen base VLA (not a registered submodule)."""
        return self._base

    @property
    def base_dir(self) -> Path:
        return self._base_dir

    def _check_features_against_base(self) -> None:
        """The dataset/env features must be what the base consumes; copy the base's when none are given."""
        base_cfg = self._base.config
        if not self.config.input_features:
            self.config.input_features = dict(base_cfg.input_features)
        if not self.config.output_features:
            self.config.output_features = dict(base_cfg.output_features)
        for key, ft in base_cfg.input_features.items():
            if key not in self.config.input_features:
                raise ValueError(
                    f"The base VLA at {str(self._base_dir)!r} needs input {key!r} {tuple(ft.shape)}, which the "
                    f"dataset/env does not provide (it has {sorted(self.config.input_features)}). Rename cameras "
                    "with --rename_map / --env.features_map, or use a base trained on these cameras."
                )
            given = self.config.input_features[key]
            if ft.type is not FeatureType.VISUAL and tuple(given.shape) != tuple(ft.shape):
                raise ValueError(f"Input {key!r} has shape {tuple(given.shape)}, the base expects {tuple(ft.shape)}.")
        base_act = base_cfg.output_features[ACTION].shape
        act = self.config.output_features.get(ACTION)
        if act is None or tuple(act.shape) != tuple(base_act):
            raise ValueError(
                f"Action dim mismatch: the dataset/env has action {None if act is None else tuple(act.shape)}, "
                f"the base VLA at {str(self._base_dir)!r} outputs {tuple(base_act)}."
            )

    def _apply(self, fn, recurse: bool = True):
        super()._apply(fn, recurse)
        if "_base" in self.__dict__:
            self._base._apply(fn, recurse)
        return self

    def train(self, mode: bool = True) -> RL2Policy:
        super().train(mode)
        if "_base" in self.__dict__:
            self._base.eval()  # frozen: no dropout, whatever the wrapper's mode
        return self

    # --------------------------------------------------------------------------------- LeRobot API
    def get_optim_params(self) -> list[nn.Parameter]:
        params = [p for p in self.parameters() if p.requires_grad]
        if not params:
            raise RuntimeError(
                "This rl2 policy has no trainable heads in this version of lerobot_policy_rl2 "
                "(the steering head arrives with --policy.steering.*)."
            )
        return params

    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        if "_base" in self.__dict__:
            self._base.reset()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        raise RuntimeError(
            "Training an rl2 policy needs a steering head (--policy.steering.*), not provided by this version."
        )

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], noise: Tensor | None = None, **kwargs: Any) -> Tensor:
        """One action chunk (B, chunk_size, action_dim), unnormalized, on the policy's device.

        ``batch`` is what the rl2 preprocessor outputs: raw observations plus ``task`` strings. The base's
        own processors normalize and tokenize them. ``noise`` (B, chunk, max_action_dim) fixes the flow noise.
        """
        base_batch = self._base_pre(dict(batch))
        chunk = (
            self._base.predict_action_chunk(base_batch, noise=noise)
            if noise is not None
            else (self._base.predict_action_chunk(base_batch))
        )
        device = chunk.device
        return self._base_post(chunk).to(device)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], noise: Tensor | None = None, **kwargs: Any) -> Tensor:
        """Next action (B, action_dim); replans every ``n_action_steps`` like LeRobot's own policies."""
        if len(self._action_queue) == 0:
            chunk = self.predict_action_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

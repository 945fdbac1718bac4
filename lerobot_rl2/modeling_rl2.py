"""``RL2Policy``: a frozen base VLA plus RL² heads, as a LeRobot policy (``name = "rl2"``).

The base VLA is loaded from ``config.base_policy_path`` and kept *outside* the ``nn.Module`` registry, so
``model.safetensors`` of an rl2 checkpoint holds only the heads, optimizers and DDP never see the base,
and ``.to(device)`` still reaches it (``_apply`` override). The base's own saved pre/post-processors
(tokenizer, normalization stats, prompt format) run inside this class: the rl2 pipeline around it is
pass-through.
"""

from __future__ import annotations

import logging
import weakref
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, DONE, REWARD
from torch import Tensor, nn

from lerobot_rl2.bases.loading import (
    OPENVLA,
    base_kind,
    check_safetensors,
    load_base_policy,
    load_base_processors,
    resolve_base_dir,
    weights_fingerprint,
)
from lerobot_rl2.bases.openvla import OpenVLABase, OpenVLAExtractor
from lerobot_rl2.configuration_rl2 import RL2Config
from lerobot_rl2.data.extraction import (
    CHUNK_REWARD,
    LATENT,
    META_FILE,
    NEXT_LATENT,
    NEXT_MASK,
    RL2_PREFIX,
    LatentExtractor,
    RewardConvention,
    chunked_td,
    convention_rewards,
    episode_ends,
)
from lerobot_rl2.data.recording import fault_point
from lerobot_rl2.data.rephrases import load_rephrases, prompts_for
from lerobot_rl2.heads import make_steering_head
from lerobot_rl2.heads.calibration import (
    CONVERT_HINT,
    LEGACY_BANDS,
    STATE_FILE,
    CalibrationError,
    RL2State,
    make_calibration,
)
from lerobot_rl2.heads.conformal import COMBINED_BAND
from lerobot_rl2.heads.contrastive import ContrastiveVerifierModel
from lerobot_rl2.heads.detector import make_detector
from lerobot_rl2.heads.networks import SteeringBatch, network_param_groups
from lerobot_rl2.heads.verifiers import make_verifier
from lerobot_rl2.inference.flow import FlowCandidates
from lerobot_rl2.inference.gaussian import GaussianCandidates
from lerobot_rl2.inference.planner import Planner, StepTelemetry
from lerobot_rl2.inference.telemetry import TelemetryWriter

PROMPT_MODES = ("rephrase", "rbf", "compose_always", "compose_adaptive")


class RL2Policy(PreTrainedPolicy):
    """RL² around a frozen base VLA: pi0 / pi0.5 / SmolVLA (flow) or OpenVLA (autoregressive); see
    ``configuration_rl2`` for the options and ``calibration`` for the learned state besides the weights."""

    config_class = RL2Config
    name = "rl2"
    # Set by rl2-collect-rollouts: every replanning step (vanilla too) keeps its latents in ``last_latents``.
    record_latents: bool = False

    def __init__(self, config: RL2Config, dataset_stats: dict | None = None, dataset_meta: Any = None,
                 rl2_state: RL2State | None = None, **kwargs: Any):  # fmt: skip
        super().__init__(config)
        config.require_base()
        from lerobot_rl2.patches import install

        install("dataset_query")  # lerobot-train --policy.type=rl2 reads its batches through it (same tensors)
        # learned state besides the weights (rl2_state.json): detector calibration, contrastive verifier
        object.__setattr__(self, "rl2_state", rl2_state or RL2State())
        calibration = self.rl2_state.detector
        if config.mode == "compose_adaptive" and calibration is None:
            raise ValueError(
                "--policy.mode=compose_adaptive needs a trained detector with a calibrated conformal band, and this "
                "checkpoint has none. Train and calibrate one (rl2-train-detector), or pick another mode."
            )
        if calibration is not None:
            for name in ("alpha", "unseen_alpha"):
                if getattr(config.detector, name) is not None:
                    calibration.check_alpha(getattr(config.detector, name), f"--policy.detector.{name}")
        self._rephrases = load_rephrases(config.rephrases_path) if config.rephrases_path else None
        if config.mode in PROMPT_MODES and config.sampling.num_prompts > 1 and self._rephrases is None:
            raise ValueError(
                f"--policy.mode={config.mode} samples {config.sampling.num_prompts} prompts per step: give "
                "--policy.rephrases_path=<YAML/JSON: instruction -> list of rephrases>, or "
                "--policy.sampling.num_prompts=1."
            )
        # offline-RL columns (rl2-extract-latents) are data, not observations the policy consumes
        given = config.input_features or {}
        self._from_stored_latents = config.latent_source == "dataset" and any(k.startswith(RL2_PREFIX) for k in given)
        config.input_features = {k: v for k, v in given.items() if not k.startswith(RL2_PREFIX)}
        base_dir = resolve_base_dir(config.base_policy_path, config.base_policy_revision)
        object.__setattr__(self, "_base_kind", base_kind(base_dir))
        if self._base_kind == OPENVLA:
            extractor, action_dim = self._load_openvla_base(base_dir)
        else:
            extractor, action_dim = self._load_lerobot_base()
        self.steering = make_steering_head(config.steering, obs_dim=extractor.latent_dim)
        self.detector = make_detector(config.detector, extractor.feature_dim(config.detector_latent))
        self._warned_tasks: set[str] = set()
        vc = config.verifier
        if vc.type == "contrastive":
            if not self.rl2_state.contrastive_verifier:
                raise ValueError(
                    "--policy.verifier.type=contrastive needs a trained contrastive verifier in the checkpoint and "
                    "this one has none: train it on demos with rl2-train-verifier --policy.path=<this checkpoint>."
                )
            self.contrastive = ContrastiveVerifierModel(vc, action_dim)
        verifier = make_verifier(vc, self.steering, config.steering.horizon, config.steering.action_dims,
                                 self._modules.get("contrastive"))  # fmt: skip
        if self.is_autoregressive:
            generator = GaussianCandidates(config, self._base, self.steering)
        else:
            generator = FlowCandidates(config, extractor.sampler, self.steering)
        object.__setattr__(self, "_planner", Planner(config, generator, verifier, self.detector))
        if dataset_meta is not None and config.latent_source == "dataset":
            self._check_latent_columns(dataset_meta, base_dir)
        self.reset()

    def _load_lerobot_base(self) -> tuple[LatentExtractor, int]:
        """A LeRobot flow-matching base (pi0 / pi05 / smolvla) with its own saved processors."""
        config = self.config
        base, base_dir = load_base_policy(config.base_policy_path, config.base_policy_revision, device=config.device)
        base_pre, base_post = load_base_processors(base_dir)
        # Plain attributes, not submodules: the frozen base must stay out of state_dict() / parameters().
        object.__setattr__(self, "_base", base)
        object.__setattr__(self, "_base_dir", base_dir)
        object.__setattr__(self, "_base_pre", base_pre)
        object.__setattr__(self, "_base_post", base_post)
        self._check_features_against_base()
        extractor = LatentExtractor(base, base_pre, base_post, config.latent)
        object.__setattr__(self, "_extractor", extractor)
        self._check_steering_fits_base()
        return extractor, base.config.output_features[ACTION].shape[0]

    def _load_openvla_base(self, base_dir: Path) -> tuple[OpenVLAExtractor, int]:
        """An autoregressive OpenVLA-style base: one camera + instruction in, one action per step out. The
        features come from the dataset / env (OpenVLA's config has no LeRobot feature spec)."""
        config = self.config
        cameras = [k for k, ft in config.input_features.items() if ft.type is FeatureType.VISUAL]
        if not cameras:
            raise ValueError(
                f"The OpenVLA base at {str(base_dir)!r} needs a camera, and no visual input feature is known: train / "
                "evaluate through lerobot-train / lerobot-eval (they pass the dataset's / env's features), or set "
                "config.input_features."
            )
        base = OpenVLABase.load(base_dir, config.openvla, cameras, device=config.device)
        object.__setattr__(self, "_base", base)
        object.__setattr__(self, "_base_dir", base_dir)
        a = base.action_dim
        act = (config.output_features or {}).get(ACTION)
        if act is None:
            config.output_features = {**(config.output_features or {}), ACTION: PolicyFeature(FeatureType.ACTION, (a,))}
        elif tuple(act.shape) != (a,):
            raise ValueError(
                f"Action dim mismatch: the dataset/env has action {tuple(act.shape)}, the OpenVLA base at "
                f"{str(base_dir)!r} outputs {a} dims (norm_stats {config.openvla.unnorm_key or 'default'!r})."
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
        extractor = OpenVLAExtractor(base)
        object.__setattr__(self, "_extractor", extractor)
        return extractor, a

    # ------------------------------------------------------------------------------------- base access
    @property
    def base(self) -> PreTrainedPolicy | OpenVLABase:
        """The frozen base VLA (not a registered submodule)."""
        return self._base

    @property
    def is_autoregressive(self) -> bool:
        """True for an OpenVLA-style base (Gaussian-perturbation steering), False for flow-matching bases."""
        return self._base_kind == OPENVLA

    @property
    def inference_step(self) -> int:
        """Replanning steps run since the last ``reset()``."""
        return self._step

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
            if key not in self.config.input_features and ft.type is FeatureType.VISUAL and self._from_stored_latents:
                # a latents dataset written with --keep_images=false: training never reads the cameras; the
                # checkpoint keeps the base's camera features, which eval / deployment must provide
                self.config.input_features[key] = ft
                continue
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

    def _check_steering_fits_base(self) -> None:
        sc, base_cfg = self.config.steering, self._base.config
        action_dim = base_cfg.output_features[ACTION].shape[0]
        if sc.action_dims > action_dim or sc.horizon > base_cfg.chunk_size:
            raise ValueError(
                f"--policy.steering covers {sc.horizon} steps x {sc.action_dims} dims, but the base VLA produces "
                f"chunks of {base_cfg.chunk_size} x {action_dim}; lower --policy.steering.horizon / action_dims."
            )

    def _check_latent_columns(self, dataset_meta: Any, base_dir: Path) -> None:
        """Training from rl2.* columns: they must exist, come from this base's weights and match this latent /
        horizon configuration."""
        import json

        missing = [k for k in (LATENT, NEXT_LATENT, CHUNK_REWARD, NEXT_MASK) if k not in dataset_meta.features]
        if missing and self.is_autoregressive:
            raise ValueError(
                f"The dataset has no {missing} columns, and rl2-extract-latents writes them for flow-matching bases "
                "only: with an OpenVLA base train with --policy.latent_source=base (latents computed on the fly)."
            )
        if missing:
            raise ValueError(
                f"The dataset has no {missing} columns. Write them with `rl2-extract-latents "
                f"--base_policy_path={self.config.base_policy_path} ...`, or train with --policy.latent_source=base "
                "(computes latents on the fly, slower)."
            )
        meta_file = Path(dataset_meta.root) / "meta" / META_FILE
        if not meta_file.is_file():
            return
        meta = json.loads(meta_file.read_text())
        want = {"latent": vars(self.config.latent), "horizon": self.config.steering.horizon,
                "discount": self.config.steering.discount, "latent_dim": self._extractor.latent_dim}  # fmt: skip
        got = {k: meta.get(k) for k in want}
        if got != want:
            raise ValueError(
                f"The dataset's rl2 latents were extracted with {got}, but this policy is configured for {want}. "
                "Re-run rl2-extract-latents with matching --latent.* / --horizon / --discount."
            )
        made_from = meta.get("identity", {}).get("base_fingerprint")
        here = weights_fingerprint(base_dir)
        if made_from is None:
            raise ValueError(
                f"The dataset's rl2 latents ({meta_file.parent.parent}) carry no record of the base weights they came "
                "from (written by an older rl2-extract-latents): extract them again with `rl2-extract-latents "
                f"--base_policy_path={self.config.base_policy_path}`."
            )
        if made_from != here:
            raise ValueError(
                f"The dataset's rl2 latents ({meta_file.parent.parent}) were extracted from the base "
                f"{meta.get('base_policy_path')!r} (weights fingerprint {made_from}), and this policy's base "
                f"{self.config.base_policy_path!r} has fingerprint {here}: a head trained on them would steer another "
                f"VLA. Extract latents with `rl2-extract-latents --base_policy_path={self.config.base_policy_path}`, "
                "or set --policy.base_policy_path to the base they came from."
            )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: RL2Config | None = None,
                        **kwargs: Any) -> RL2Policy:  # fmt: skip
        """LeRobot's loading, plus the checkpoint's learned state (``rl2_state.json``, validated: a bad file fails
        here with its path and the field)."""
        where = _checkpoint_file_dir(pretrained_name_or_path, STATE_FILE, kwargs)
        rl2_state = RL2State() if where is None else RL2State.load(where)
        return super().from_pretrained(pretrained_name_or_path, config=config, rl2_state=rl2_state, **kwargs)

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        super()._save_pretrained(save_directory, state_dict)
        self.rl2_state.save(Path(save_directory))

    @classmethod
    def _load_as_safetensor(cls, model: RL2Policy, model_file: str, map_location: str, strict: bool) -> RL2Policy:
        """Load the heads, first checking that the saved shapes fit this base / latent / action configuration
        (torch would only report a size mismatch)."""
        from safetensors import safe_open

        check_safetensors(model_file, "The rl2 heads' weights")
        state = model.state_dict()
        bad = []
        with safe_open(model_file, framework="pt") as f:
            if LEGACY_BANDS in f.keys():  # noqa: SIM118
                raise CalibrationError(f"{model_file} holds detector bands in its weights, the layout before "
                                       f"rl2_state.json: {CONVERT_HINT}")  # fmt: skip
            for key in f.keys():  # noqa: SIM118 - safe_open handles are not iterable
                if key in state and tuple(f.get_slice(key).get_shape()) != tuple(state[key].shape):
                    bad.append(f"{key}: saved {tuple(f.get_slice(key).get_shape())}, here {tuple(state[key].shape)}")
        if bad:
            cfg = model.config
            raise ValueError(
                f"The rl2 heads in {model_file} do not fit this configuration: {'; '.join(bad[:3])}. The steering "
                f"head sees {model.steering.obs_dim}-d latents (base {cfg.base_policy_path!r}, --policy.latent "
                f"{vars(cfg.latent)}) and {cfg.steering.horizon}x{cfg.steering.action_dims} action blocks here. "
                "Use the base and --policy.latent.* / --policy.steering.* the heads were trained with, or retrain "
                "them (lerobot-train --policy.type=rl2 ...)."
            )
        return super()._load_as_safetensor(model, model_file, map_location, strict)

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: Any = None,
        dataset_meta: Any = None,
    ) -> Any:
        """Model card for the pushed heads: base reference, dataset, algorithm, hyperparameters, how to run."""
        from dataclasses import asdict
        from importlib.resources import files

        from huggingface_hub import ModelCard, ModelCardData

        base = str(self.config.base_policy_path)
        is_hub_id = not Path(base).exists() and base.count("/") == 1
        card_data = ModelCardData(
            license=license or "apache-2.0",
            library_name="lerobot",
            pipeline_tag="robotics",
            tags=sorted(set(tags or []) | {"robotics", "lerobot", "rl2", self.config.steering.algo}),
            model_name="rl2",
            datasets=dataset_repo_id,
            base_model=base if is_hub_id else None,
        )
        template = files("lerobot_rl2.templates").joinpath("rl2_modelcard.md").read_text(encoding="utf-8")
        return ModelCard.from_template(
            card_data,
            template_str=template,
            base_policy_path=base,
            base_policy_revision=self.config.base_policy_revision or "unpinned",
            base_type=OPENVLA if self.is_autoregressive else self._base.config.type,
            dataset_repo_id=dataset_repo_id,
            algo=self.config.steering.algo,
            steering=asdict(self.config.steering),
            latent=asdict(self.config.latent),
            latent_dim=self.steering.obs_dim,
            repo_id=self.config.repo_id or "<repo id>",
            steps=getattr(cfg, "steps", None),
            batch_size=getattr(cfg, "batch_size", None),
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
    def get_optim_params(self) -> list[dict]:
        """The steering head's online networks, one parameter group each (targets are EMA copies, the base is
        frozen, the detector has its own trainer)."""
        return network_param_groups(self.steering)

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step: EMA target updates."""
        self.steering.update_targets()

    def reset(self) -> None:
        if getattr(self, "_telemetry_writer", None) is not None:
            self._telemetry_writer.end_batch()
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._step = 0
        self._current_prompts: list[str] | None = None
        self.telemetry: list[StepTelemetry] = []
        self.last_latents: dict[str, Tensor] | None = None
        self._history: deque[Tensor] = deque(maxlen=max(1, self.config.verifier.contrastive_history))
        if "_base" in self.__dict__:
            self._base.reset()
        if "detector" in self._modules:
            self.detector.reset()

    def set_detector(self, detector: nn.Module, step_agg: str | None = None) -> None:
        """Install a trained failure detector (its latent uses ``step_agg`` over denoising steps)."""
        self.config.detector.step_agg = step_agg
        self.detector = detector.to(self.steering.critic.out.weight.device)
        self._planner.detector = self.detector

    def set_detector_bands(self, bands: dict[str, dict[float, Any]], alpha: float | None = None,
                           replan_steps: int | None = None, unseen_alpha: float | None = None) -> None:  # fmt: skip
        """Install calibrated conformal bands ``{instruction or "*": {alpha: values on inference steps}}`` (every
        task with the same alphas; shorter bands are edge-padded) and the α that runs (``unseen_alpha``: for
        instructions without a band of their own; see :mod:`lerobot_rl2.heads.calibration`). Run-time α overrides in the
        config are cleared: they named the old bands' α."""
        calibration = make_calibration(bands, replan_steps or self.config.n_action_steps, alpha, unseen_alpha)
        self.rl2_state.detector = calibration
        self.config.detector.alpha = self.config.detector.unseen_alpha = None

    def set_detector_band(self, band: Any, alpha: float = 0.1) -> None:
        """One band for every task (the combined band only)."""
        self.set_detector_bands({COMBINED_BAND: {alpha: band}}, alpha=alpha)

    def install_contrastive_verifier(self, model: nn.Module, cfg: Any) -> None:
        """Make ``model`` (a trained :class:`ContrastiveVerifierModel`, ``cfg`` its VerifierConfig) this policy's
        verifier: its weights go into the checkpoint and ``rl2_state.json`` records it."""
        from dataclasses import replace

        self.config.verifier = replace(cfg, type="contrastive")
        self.contrastive = model.to(self.steering.critic.out.weight.device)
        self.rl2_state.contrastive_verifier = True
        self._planner.verifier = make_verifier(self.config.verifier, self.steering, self.config.steering.horizon,
                                               self.config.steering.action_dims, self.contrastive)  # fmt: skip

    def band_limits(self, step: int, tasks: list[str]) -> Tensor:
        """Band value per observation at inference step ``step``: the task's band (``--policy.detector.band=
        per_task``; the combined one for instructions it was not calibrated on) at the running α, with the
        step mapped through env time when this policy replans at another rate than calibration did."""
        dc, cal = self.config.detector, self.rl2_state.detector
        per_task = dc.band == "per_task"
        rows = []
        for t in tasks:
            if per_task and t not in cal.bands and t not in self._warned_tasks:
                self._warned_tasks.add(t)
                logging.getLogger(__name__).warning("no calibrated band for task %r: using the combined band", t)
            rows.append(cal.band(t, per_task=per_task, alpha=dc.alpha, unseen_alpha=dc.unseen_alpha))
        band = torch.from_numpy(np.stack(rows))  # (B, L)
        length = band.shape[1]
        pos = step * self.config.n_action_steps / cal.replan_steps
        lo = min(int(pos), length - 1)
        hi = min(lo + 1, length - 1)
        frac = min(pos - int(pos), 1.0) if hi > lo else 0.0
        return band[:, lo] * (1 - frac) + band[:, hi] * frac if frac else band[:, lo]

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict]:
        """One QAM / BC update's losses on a lerobot-train batch (``reduction`` other than mean unsupported)."""
        if reduction != "mean":
            raise ValueError("rl2 trains with reduction='mean' only (no per-sample weighting)")
        fault_point("train_step")  # kill-and-resume tests (LEROBOT_RL2_FAULT); a no-op otherwise
        head = self.steering
        if int(head.noise_seed) < 0:  # the first update: from lerobot-train's --seed, then kept in the checkpoint
            head.noise_seed.fill_(int(torch.randint(0, 2**31 - 1, ())))
        seed = int(head.noise_seed) * 1_000_003 + int(head.updates)
        head.updates += 1
        # the update's noise depends on (noise_seed, update number) only, not on what else drew from torch's RNG
        # before it: a run resumed from a checkpoint draws what the uninterrupted run drew
        device = next(head.parameters()).device
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(seed)
            sb = self.steering_batch(batch)
            loss, info = head.compute_losses(sb)
        return loss, info

    def _normalized_head_actions(self, batch: dict[str, Any]) -> Tensor:
        """The dataset's action chunk in the base's normalized space, first H steps x A dims, flattened."""
        if self.is_autoregressive:
            actions = self._base.normalize(batch[ACTION].float())
        else:
            actions = self._base_pre(dict(batch))[ACTION]
        if actions.dim() == 2:
            raise ValueError("rl2 training needs action chunks: the dataset must provide action delta indices")
        sc = self.config.steering
        return actions[:, : sc.horizon, : sc.action_dims].reshape(actions.shape[0], -1).float()

    def steering_batch(self, batch: dict[str, Any]) -> SteeringBatch:
        """Latents, normalized action chunk and chunked-TD targets for a training batch."""
        if self.config.latent_source == "dataset":
            missing = [k for k in (LATENT, NEXT_LATENT, CHUNK_REWARD, NEXT_MASK) if k not in batch]
            if missing:
                raise KeyError(f"batch lacks {missing}: run rl2-extract-latents, or use --policy.latent_source=base")
            return SteeringBatch(
                obs=batch[LATENT].float(), actions=self._normalized_head_actions(batch),
                chunk_reward=batch[CHUNK_REWARD].float().reshape(-1), next_obs=batch[NEXT_LATENT].float(),
                next_mask=batch[NEXT_MASK].float().reshape(-1), valid=self._chunk_valid(batch),
            )  # fmt: skip
        return self._steering_batch_on_the_fly(batch)

    def _chunk_valid(self, batch: dict[str, Any]) -> Tensor | None:
        """1 where the head's H actions all lie inside the episode: LeRobot pads an action chunk that runs past the
        episode's end with its last action and flags it in ``action_is_pad``; QAM leaves such chunks out of its
        critic and BC losses (``valid[..., -1]``). None when the batch has no pad flags."""
        pad = batch.get(f"{ACTION}_is_pad")
        if pad is None:
            return None
        return (~pad[:, self.config.steering.horizon - 1].bool()).float().to(self.steering.critic.out.weight.device)

    @torch.no_grad()
    def _td_table(self, meta: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per frame of the training dataset (built once): reward and done — the dataset's own ``next.reward`` /
        ``next.done`` where it has them, else the V-GPS/RL² convention, as rl2-extract-latents decides — and its
        episode's last frame."""
        if getattr(self, "_td_cache", None) is None:
            episode_index = np.empty(int(max(meta.episodes["dataset_to_index"])), dtype=np.int64)
            for e, (a, b) in enumerate(zip(meta.episodes["dataset_from_index"], meta.episodes["dataset_to_index"],
                                           strict=True)):  # fmt: skip
                episode_index[int(a) : int(b)] = e
            if REWARD in meta.features:
                reward, done = _reward_columns(Path(meta.root), len(episode_index))
            else:
                reward, done = convention_rewards(episode_index, RewardConvention())
            self._td_cache = (reward, done, episode_ends(episode_index))
        return self._td_cache

    def _steering_batch_on_the_fly(self, batch: dict[str, Any]) -> SteeringBatch:
        """Same quantities as rl2-extract-latents writes, from frames t and t+H (observation delta indices)."""
        sc = self.config.steering
        meta = getattr(self.config, "_runtime_dataset_meta", None)
        if meta is None:
            raise RuntimeError("--policy.latent_source=base needs the dataset metadata (train with lerobot-train)")
        obs_keys = [
            k
            for k in batch
            if k.startswith("observation.") and not k.endswith("_is_pad") and not k.startswith(RL2_PREFIX)
        ]
        now = {k: (batch[k][:, 0] if k in obs_keys else v) for k, v in batch.items()}
        nxt = {k: batch[k][:, 1] for k in obs_keys}
        nxt["task"] = batch["task"]
        index = batch["index"].long().reshape(-1)
        reward, done, ends = self._td_table(meta)
        chunk_reward, next_mask, next_index = chunked_td(reward, done, ends, index.numpy(), sc.horizon, sc.discount)
        obs, _ = self._extractor({k: v for k, v in now.items() if k in obs_keys or k == "task"}, index.tolist())
        next_obs, _ = self._extractor(nxt, next_index.tolist())
        reward, mask = torch.from_numpy(chunk_reward), torch.from_numpy(next_mask)
        dev = self.steering.critic.out.weight.device
        return SteeringBatch(
            obs=obs.to(dev), actions=self._normalized_head_actions(now).to(dev), chunk_reward=reward.to(dev),
            next_obs=next_obs.to(dev), next_mask=mask.to(dev), valid=self._chunk_valid(batch),
        )  # fmt: skip

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], noise: Tensor | None = None, **kwargs: Any) -> Tensor:
        """One action chunk (B, chunk_size, action_dim), unnormalized, on the policy's device.

        ``batch`` is what the rl2 preprocessor outputs: raw observations plus ``task`` strings. The base's
        own processors normalize and tokenize them. ``vanilla`` runs the base's own sampler (``noise``
        (B, chunk, max_action_dim) fixes its flow noise); every other mode runs Algorithm 1
        (:class:`~lerobot_rl2.inference.planner.Planner`).
        """
        if self.config.mode != "vanilla" or self.record_latents or self.is_autoregressive:
            return self._plan(batch)
        base_batch = self._base_pre(dict(batch))
        chunk = (
            self._base.predict_action_chunk(base_batch, noise=noise)
            if noise is not None
            else (self._base.predict_action_chunk(base_batch))
        )
        device = chunk.device
        return self._base_post(chunk).to(device)

    def _plan(self, batch: dict[str, Any]) -> Tensor:
        tasks = batch.get("task")
        b = next(v.shape[0] for k, v in batch.items() if isinstance(v, Tensor) and k.startswith("observation."))
        tasks = [tasks] * b if isinstance(tasks, str) else list(tasks or [""] * b)
        if self._current_prompts is None or len(self._current_prompts) != b:
            self._current_prompts = list(tasks)
        p = self.config.sampling.num_prompts if self.config.mode in PROMPT_MODES else 1
        prompts = [prompts_for(self._rephrases, t, cur, p) for t, cur in zip(tasks, self._current_prompts, strict=True)]
        limits = self.band_limits(self._step, tasks) if self.config.mode == "compose_adaptive" else None
        history = torch.stack(list(self._history), 1) if self._history else None  # (B, h, A) executed actions
        if history is not None and history.shape[0] != b:
            history = None
        chunk, winners, telemetry = self._planner.plan(batch, prompts, self._step, history=history, band=limits)
        self.last_latents = self._planner.last_latents
        self._current_prompts = [prompts[i][w] for i, w in enumerate(winners)]
        self.telemetry.append(telemetry)
        if self.config.telemetry_dir:
            if getattr(self, "_telemetry_writer", None) is None:
                self._telemetry_writer = TelemetryWriter(self.config.telemetry_dir, self.config.n_action_steps)
                weakref.finalize(self, self._telemetry_writer.close)  # last batch plotted at exit / when freed
            self._telemetry_writer.write(telemetry)
        self._step += 1
        return chunk

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], noise: Tensor | None = None, **kwargs: Any) -> Tensor:
        """Next action (B, action_dim); replans every ``n_action_steps`` like LeRobot's own policies."""
        if len(self._action_queue) == 0:
            chunk = self.predict_action_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        action = self._action_queue.popleft()
        self._history.append(action)
        return action


def _reward_columns(root: Path, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``next.reward`` / ``next.done`` of every frame of the dataset at ``root``, by frame index."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").rglob("*.parquet"))
    names = set(pq.read_schema(files[0]).names) if files else set()
    if DONE not in names:
        raise ValueError(f"{root} has {REWARD} but no {DONE}: chunked-TD targets need both (or neither: then the "
                         "RL² reward convention is used)")  # fmt: skip
    reward, done = np.zeros(n, dtype=np.float32), np.zeros(n, dtype=bool)
    for f in files:
        t = pq.read_table(f, columns=["index", REWARD, DONE]).to_pydict()
        idx = np.asarray(t["index"], dtype=np.int64)
        reward[idx] = np.asarray(t[REWARD], dtype=np.float32).reshape(len(idx), -1)[:, 0]
        done[idx] = np.asarray(t[DONE], dtype=bool).reshape(len(idx), -1)[:, 0]
    return reward, done


def _checkpoint_file_dir(path: str | Path, filename: str, hub_kwargs: dict[str, Any]) -> Path | None:
    """The local folder holding ``filename`` of a checkpoint (a folder, or a Hub id whose file is downloaded);
    None for a Hub checkpoint without it (the file is optional: an untrained checkpoint)."""
    if Path(path).is_dir():
        return Path(path)
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError

    keys = ("revision", "cache_dir", "force_download", "proxies", "token", "local_files_only")
    try:
        return Path(hf_hub_download(repo_id=str(path), filename=filename,
                                    **{k: hub_kwargs[k] for k in keys if k in hub_kwargs})).parent  # fmt: skip
    except EntryNotFoundError:
        return None

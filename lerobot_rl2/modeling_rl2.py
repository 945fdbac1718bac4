"""``RL2Policy``: a frozen base VLA plus RL² heads, as a LeRobot policy (``name = "rl2"``).

Loading goes base → heads → planner. The base (:func:`lerobot_rl2.bases.vla.load_vla`: pi0 / pi0.5 / SmolVLA or
OpenVLA, one interface) is kept *outside* the ``nn.Module`` registry, so ``model.safetensors`` of an rl2 checkpoint
holds only the heads, optimizers and DDP never see the base, and ``.to(device)`` still reaches it (``_apply``
override). The base's own saved pre/post-processors (tokenizer, normalization stats, prompt format) run inside it:
the rl2 pipeline around this class is pass-through. Learned state besides the weights (detector bands, α, verifier
status) is ``rl2_state.json`` (:mod:`lerobot_rl2.heads.calibration`).
"""

from __future__ import annotations

import logging
import weakref
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_rl2.bases.loading import resolve_base_dir
from lerobot_rl2.bases.vla import FrozenVLA, load_vla
from lerobot_rl2.configuration_rl2 import RL2Config
from lerobot_rl2.data.extraction import RL2_PREFIX, check_latent_columns
from lerobot_rl2.data.recording import fault_point
from lerobot_rl2.data.rephrases import load_rephrases, prompts_for
from lerobot_rl2.data.training_batch import SteeringBatches
from lerobot_rl2.heads import make_steering_head
from lerobot_rl2.heads.calibration import (
    STATE_FILE,
    RL2State,
    check_heads_file,
    check_provenance,
    checkpoint_file_dir,
    make_calibration,
)
from lerobot_rl2.heads.conformal import COMBINED_BAND, band_at_env_step
from lerobot_rl2.heads.contrastive import ContrastiveVerifierModel
from lerobot_rl2.heads.detector import make_detector
from lerobot_rl2.heads.host_memory import keep_freed_memory
from lerobot_rl2.heads.networks import SteeringBatch, network_param_groups
from lerobot_rl2.heads.novelty import NoveltyTest
from lerobot_rl2.heads.verifiers import Verifier, make_verifier
from lerobot_rl2.inference.planner import Planner, StepTelemetry
from lerobot_rl2.inference.rtc import RTCGuidance, check_rtc_call, leftover_rows, make_rtc_processor
from lerobot_rl2.inference.telemetry import TelemetryWriter

PROMPT_MODES = ("rephrase", "rbf", "compose_always", "compose_adaptive")


class RL2Policy(PreTrainedPolicy):
    """RL² around a frozen base VLA: pi0 / pi0.5 / SmolVLA (flow) or OpenVLA (autoregressive); see
    ``configuration_rl2`` for the options and ``heads.calibration`` for the learned state besides the weights."""

    config_class = RL2Config
    name = "rl2"
    # Set by rl2-collect-rollouts: every replanning step (vanilla too) keeps its latents in ``last_latents``.
    record_latents: bool = False

    def __init__(self, config: RL2Config, dataset_stats: dict | None = None, dataset_meta: Any = None,
                 rl2_state: RL2State | None = None, **kwargs: Any):  # fmt: skip
        super().__init__(config)
        # building draws its random initial weights from a fork of the caller's stream: what a mode samples after
        # loading (lerobot-eval seeds first) does not depend on which heads the checkpoint holds
        cuda = [torch.cuda.current_device()] if torch.cuda.is_available() else []
        with torch.random.fork_rng(devices=cuda):
            self._build(config, dataset_meta, rl2_state)

    def _build(self, config: RL2Config, dataset_meta: Any, rl2_state: RL2State | None) -> None:
        config.require_base()
        from lerobot_rl2.patches import install

        install("dataset_query")  # lerobot-train --policy.type=rl2 reads its batches through it (same tensors)
        object.__setattr__(self, "rl2_state", rl2_state or RL2State())
        self._check_state()
        self._rephrases = load_rephrases(config.rephrases_path) if config.rephrases_path else None
        if config.mode in PROMPT_MODES and config.sampling.num_prompts > 1 and self._rephrases is None:
            raise ValueError(
                f"--policy.mode={config.mode} samples {config.sampling.num_prompts} prompts per step: give "
                "--policy.rephrases_path=<YAML/JSON: instruction -> list of rephrases>, or "
                "--policy.sampling.num_prompts=1."
            )
        # offline-RL columns (rl2-extract-latents) are data, not observations the policy consumes
        given = config.input_features or {}
        stored = config.latent_source == "dataset" and any(k.startswith(RL2_PREFIX) for k in given)
        config.input_features = {k: v for k, v in given.items() if not k.startswith(RL2_PREFIX)}
        base_dir = resolve_base_dir(config.base_policy_path, config.base_policy_revision)
        vla = load_vla(config, base_dir, from_stored_latents=stored)
        object.__setattr__(self, "_vla", vla)  # a plain attribute: the frozen base stays out of state_dict()
        check_provenance(self.rl2_state, vla.directory, config.base_policy_path,
                         None if dataset_meta is None else Path(dataset_meta.root))  # fmt: skip
        self.steering = make_steering_head(config.steering, obs_dim=vla.extractor.latent_dim)
        self.detector = make_detector(config.detector, vla.extractor.feature_dim(config.detector_latent))
        self._warned_tasks: set[str] = set()
        object.__setattr__(self, "_batches", SteeringBatches(config, vla))
        planner = Planner(config, vla.generator(config, self.steering), self._make_verifier(), self.detector)
        object.__setattr__(self, "_planner", planner)
        planner.novelty = self._novelty_test()
        if dataset_meta is not None and config.latent_source == "dataset":
            check_latent_columns(dataset_meta, config, vla.extractor.latent_dim, base_dir, vla.missing_latents_hint)
        self.init_rtc_processor()
        self.reset()

    def _check_state(self) -> None:
        """The checkpoint's learned state must hold what the mode and the run-time α overrides need."""
        config, calibration = self.config, self.rl2_state.detector
        if config.mode == "compose_adaptive" and calibration is None:
            raise ValueError(
                "--policy.mode=compose_adaptive needs a trained detector with a calibrated conformal band, and this "
                "checkpoint has none. Train and calibrate one (rl2-train-detector), or pick another mode."
            )
        if calibration is not None:
            for name in ("alpha", "unseen_alpha"):
                if getattr(config.detector, name) is not None:
                    calibration.check_alpha(getattr(config.detector, name), f"--policy.detector.{name}")

    def _novelty_test(self) -> tuple[NoveltyTest, float] | None:
        """(test, α) the gate runs with ``--policy.detector.novelty_alpha``; None without it (SAFE's band alone)."""
        alpha, calibration = self.config.detector.novelty_alpha, self.rl2_state.detector
        if alpha is None or self.config.mode != "compose_adaptive":
            return None
        if calibration is None or calibration.novelty is None:
            raise ValueError(
                "--policy.detector.novelty_alpha needs a novelty test in the checkpoint, and this one has none: "
                "re-run rl2-train-detector with --novelty_rollouts=<in-domain rollouts>, or leave novelty_alpha unset."
            )
        return calibration.novelty, calibration.novelty.check_alpha(alpha, "--policy.detector.novelty_alpha")

    def _make_verifier(self) -> Verifier:
        """The verifier of ``--policy.verifier.type`` (the contrastive one's weights are a submodule: saved)."""
        vc = self.config.verifier
        if vc.type == "contrastive":
            if not self.rl2_state.contrastive_verifier:
                raise ValueError(
                    "--policy.verifier.type=contrastive needs a trained contrastive verifier in the checkpoint and "
                    "this one has none: train it on demos with rl2-train-verifier --policy.path=<this checkpoint>."
                )
            self.contrastive = ContrastiveVerifierModel(vc, self._vla.action_dim)
        sc = self.config.steering
        return make_verifier(vc, self.steering, sc.horizon, sc.action_dims, self._modules.get("contrastive"))

    # ------------------------------------------------------------------------------------- base access
    @property
    def vla(self) -> FrozenVLA:
        """The frozen base behind its common interface (:class:`~lerobot_rl2.bases.vla.FrozenVLA`)."""
        return self._vla

    @property
    def base(self) -> Any:
        """The frozen base model itself (a LeRobot policy or an OpenVLABase; not a registered submodule)."""
        return self._vla.model

    @property
    def _extractor(self) -> Any:
        return self._vla.extractor

    @property
    def is_autoregressive(self) -> bool:
        """True for an OpenVLA-style base (Gaussian-perturbation steering), False for flow-matching bases."""
        return self._vla.autoregressive

    @property
    def inference_step(self) -> int:
        """Replanning steps run since the last ``reset()``."""
        return self._step

    @property
    def base_dir(self) -> Path:
        return self._vla.directory

    @property
    def _device(self) -> torch.device:
        """Where the heads live."""
        return next(self.steering.parameters()).device

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: RL2Config | None = None,
                        **kwargs: Any) -> RL2Policy:  # fmt: skip
        """LeRobot's loading, plus the checkpoint's learned state (``rl2_state.json``, validated: a bad file fails
        here with its path and the field)."""
        where = checkpoint_file_dir(pretrained_name_or_path, STATE_FILE, kwargs)
        rl2_state = RL2State() if where is None else RL2State.load(where)
        return super().from_pretrained(pretrained_name_or_path, config=config, rl2_state=rl2_state, **kwargs)

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        super()._save_pretrained(save_directory, state_dict)
        self.rl2_state.save(Path(save_directory))

    @classmethod
    def _load_as_safetensor(cls, model: RL2Policy, model_file: str, map_location: str, strict: bool) -> RL2Policy:
        """Load the heads, first checking the file (:func:`~lerobot_rl2.heads.calibration.check_heads_file`)."""
        cfg, sc = model.config, model.config.steering
        here = (f"The steering head sees {model.steering.obs_dim}-d latents (base {cfg.base_policy_path!r}, "
                f"--policy.latent {vars(cfg.latent)}) and {sc.horizon}x{sc.action_dims} action blocks.")  # fmt: skip
        check_heads_file(model_file, model.state_dict(), here)
        return super()._load_as_safetensor(model, model_file, map_location, strict)

    def generate_model_card(self, dataset_repo_id: str, model_type: str, license: str | None,
                            tags: list[str] | None, cfg: Any = None, dataset_meta: Any = None) -> Any:  # fmt: skip
        """Model card for the pushed heads (:func:`lerobot_rl2.templates.rl2_model_card`)."""
        from lerobot_rl2.templates import rl2_model_card

        return rl2_model_card(self, dataset_repo_id, model_type, license, tags, cfg, dataset_meta)

    def _apply(self, fn, recurse: bool = True):
        super()._apply(fn, recurse)
        if "_vla" in self.__dict__:
            self._vla.apply(fn, recurse)
        return self

    def train(self, mode: bool = True) -> RL2Policy:
        super().train(mode)
        if "_vla" in self.__dict__:
            self._vla.model.eval()  # frozen: no dropout, whatever the wrapper's mode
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
        if "_vla" in self.__dict__:
            self._vla.reset()
        if "detector" in self._modules:
            self.detector.reset()

    def set_detector(self, detector: nn.Module, step_agg: str | None = None) -> None:
        """Install a trained failure detector (its latent uses ``step_agg`` over denoising steps)."""
        self.config.detector.step_agg = step_agg
        self.detector = detector.to(self._device)
        self._planner.detector = self.detector

    def set_detector_bands(self, bands: dict[str, dict[float, Any]], alpha: float | None = None,
                           replan_steps: int | None = None, unseen_alpha: float | None = None,
                           novelty: NoveltyTest | None = None) -> None:  # fmt: skip
        """Install calibrated conformal bands ``{instruction or "*": {alpha: values on inference steps}}`` (every
        task with the same alphas; shorter bands are edge-padded) and the α that runs (``unseen_alpha``: for
        instructions without a band of their own; see :mod:`lerobot_rl2.heads.calibration`), and the first-step
        ``novelty`` test when there is one. Run-time α overrides in the config are cleared: they named the old
        bands' α."""
        calibration = make_calibration(bands, replan_steps or self.config.n_action_steps, alpha, unseen_alpha)
        calibration.novelty = novelty
        self.rl2_state.detector = calibration
        self.config.detector.alpha = self.config.detector.unseen_alpha = None
        self._planner.novelty = self._novelty_test()

    def set_detector_band(self, band: Any, alpha: float = 0.1) -> None:
        """One band for every task (the combined band only)."""
        self.set_detector_bands({COMBINED_BAND: {alpha: band}}, alpha=alpha)

    def install_contrastive_verifier(self, model: nn.Module, cfg: Any) -> None:
        """Make ``model`` (a trained :class:`ContrastiveVerifierModel`, ``cfg`` its VerifierConfig) this policy's
        verifier: its weights go into the checkpoint and ``rl2_state.json`` records it."""
        from dataclasses import replace

        self.config.verifier = replace(cfg, type="contrastive")
        self.contrastive = model.to(self._device)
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
        values = band_at_env_step(np.stack(rows), step * self.config.n_action_steps, cal.replan_steps)
        return torch.from_numpy(np.ascontiguousarray(values))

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
        if device.type == "cpu":
            keep_freed_memory()  # freed activations serve the next update: lerobot_rl2.heads.host_memory
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(seed)
            sb = self.steering_batch(batch)
            loss, info = head.compute_losses(sb)
        return loss, info

    def steering_batch(self, batch: dict[str, Any]) -> SteeringBatch:
        """Latents, normalized action chunk and chunked-TD targets for a training batch
        (:class:`~lerobot_rl2.data.training_batch.SteeringBatches`)."""
        return self._batches(batch, self._device)

    # ----------------------------------------------------------------------------- real-time chunking
    def supports_rtc(self) -> bool:
        """Real-time chunking (lerobot-rollout --inference.type=rtc) on flow bases: :mod:`lerobot_rl2.inference.rtc`."""
        return not self.is_autoregressive

    def init_rtc_processor(self) -> None:
        """LeRobot's RTC processor for ``config.rtc_config`` (lerobot-rollout sets it, then calls this)."""
        self._rtc_processor = make_rtc_processor(self.config.rtc_config)

    def _rtc_guidance(self, batch: dict[str, Any], inference_delay: int | None, prev: Tensor | None,
                      execution_horizon: int | None) -> RTCGuidance | None:  # fmt: skip
        """This step's RTC guidance, or None (no leftover yet, or RTC disabled in ``config.rtc_config``)."""
        if prev is None or (self.config.rtc_config is not None and not self.config.rtc_config.enabled):
            return None
        check_rtc_call(self.is_autoregressive)
        if self._rtc_processor is None:
            raise ValueError(
                "prev_chunk_left_over was given but real-time chunking is not set up: set policy.config.rtc_config "
                "= RTCConfig(...) and call policy.init_rtc_processor() (lerobot-rollout --inference.type=rtc does)."
            )
        leftover = self._vla.normalize_actions(leftover_rows(prev, _batch_size(batch), self._vla.action_dim))
        return RTCGuidance(self._rtc_processor, leftover, int(inference_delay or 0), execution_horizon)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], noise: Tensor | None = None,
                             inference_delay: int | None = None, prev_chunk_left_over: Tensor | None = None,
                             **kwargs: Any) -> Tensor:  # fmt: skip
        """One action chunk (B, chunk_size, action_dim), unnormalized, on the policy's device.

        ``batch`` is what the rl2 preprocessor outputs: raw observations plus ``task`` strings. The base's
        own processors normalize and tokenize them. ``vanilla`` runs the base's own sampler (``noise``
        (B, chunk, max_action_dim) fixes its flow noise); every other mode runs Algorithm 1
        (:class:`~lerobot_rl2.inference.planner.Planner`). ``inference_delay`` / ``prev_chunk_left_over``: LeRobot's
        real-time chunking, guiding every sample of the step (:mod:`lerobot_rl2.inference.rtc`).
        """
        guidance = self._rtc_guidance(batch, inference_delay, prev_chunk_left_over, kwargs.get("execution_horizon"))
        plain = self.config.mode == "vanilla" and not self.record_latents and guidance is None
        chunk = self._vla.vanilla_chunk(batch, noise) if plain else None
        return self._plan(batch, guidance) if chunk is None else chunk

    def _plan(self, batch: dict[str, Any], guidance: RTCGuidance | None = None) -> Tensor:
        tasks = batch.get("task")
        b = _batch_size(batch)
        tasks = [tasks] * b if isinstance(tasks, str) else list(tasks or [""] * b)
        if self._current_prompts is None or len(self._current_prompts) != b:
            self._current_prompts = list(tasks)
        p = self.config.sampling.num_prompts if self.config.mode in PROMPT_MODES else 1
        prompts = [prompts_for(self._rephrases, t, cur, p) for t, cur in zip(tasks, self._current_prompts, strict=True)]
        limits = self.band_limits(self._step, tasks) if self.config.mode == "compose_adaptive" else None
        history = torch.stack(list(self._history), 1) if self._history else None  # (B, h, A) executed actions
        if history is not None and history.shape[0] != b:
            history = None
        chunk, winners, telemetry = self._planner.plan(batch, prompts, self._step, history=history, band=limits,
                                                       guidance=guidance)  # fmt: skip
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


def _batch_size(batch: dict[str, Any]) -> int:
    """Observations in a batch (the leading dim of its first observation tensor)."""
    return next(v.shape[0] for k, v in batch.items() if isinstance(v, Tensor) and k.startswith("observation."))

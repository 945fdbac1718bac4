"""``RL2Config``: the ``rl2`` policy type (``--policy.type=rl2``).

RL² wraps a frozen base VLA (``base_policy_path`` + ``base_policy_revision``) with three small heads. Each
head has its own sub-config (``--policy.steering.*``, ``--policy.detector.*``, ``--policy.verifier.*``),
as do latent extraction (``--policy.latent.*``) and candidate sampling (``--policy.sampling.*``).
``--policy.mode`` picks the inference procedure (Algorithm 1 of the paper and its ablations).

The base keeps its own normalization and tokenizer: the rl2 pipeline is pass-through (IDENTITY for every
feature type) and :class:`~lerobot_rl2.modeling_rl2.RL2Policy` runs the base's saved processors itself, so
``lerobot-train`` overriding normalizer stats with the current dataset's can never change what the
frozen base sees.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamConfig, OptimizerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

MODES = (
    "vanilla",  # 1 sample, original prompt
    "repeated",  # N samples, original prompt
    "rephrase",  # P prompts x S samples
    "rl",  # steering head alone
    "concat",  # half base, half steering-head samples
    "rbf",  # rephrase + repulsive diversity guidance in early flow steps
    "compose_always",  # composed VLA + steering velocities at every step
    "compose_adaptive",  # the detector decides, per replanning step, between the fallback (vanilla) and compose
)
STEERING_ALGOS = ("qam", "bc", "cql")
DETECTOR_TYPES = ("lstm", "mlp")
VERIFIER_TYPES = ("critic", "oracle", "random", "contrastive", "remote")
SELECTION_RULES = ("hierarchical", "argmax")
ADAPTIVE_FALLBACKS = ("rephrase", "vanilla")
BASE_DTYPES = ("auto", "float32", "bfloat16")


class RL2ConfigError(Exception):
    """An invalid ``--policy.*`` value. Deliberately not a ``ValueError``: draccus turns those into an
    anonymous "Couldn't instantiate class" message, hiding what to fix."""


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise RL2ConfigError(f"--policy.{name}={value!r} is not valid; choose one of: {', '.join(choices)}.")


@dataclass
class LatentConfig:
    """Which action-expert hidden states feed the steering head and the detector.

    The latent is the input of the base's ``action_out_proj``: (tokens, width) per denoising step.
    ``token_agg`` / ``step_agg``: ``mean``, ``first``, ``last``, ``index:<r>`` (relative position r in
    [0, 1]) or ``concat:<k>`` (k evenly spaced entries, concatenated). Default = RL2-VLA's: mean over
    action tokens at denoising step 0.
    """

    token_agg: str = "mean"
    step_agg: str = "first"
    drop_state_token: bool = True  # pi0 puts a state token first in the suffix

    def __post_init__(self) -> None:
        for name in ("token_agg", "step_agg"):
            spec = getattr(self, name)
            kind, _, arg = spec.partition(":")
            if kind in ("mean", "first", "last") and not arg:
                continue
            if kind == "index" and arg.replace(".", "", 1).isdigit() and 0.0 <= float(arg) <= 1.0:
                continue
            if kind == "concat" and arg.isdigit() and int(arg) > 0:
                continue
            raise RL2ConfigError(
                f"--policy.latent.{name}={spec!r} is not valid; "
                "use mean, first, last, index:<r in [0,1]> or concat:<k>."
            )


@dataclass
class SteeringConfig:
    """The steering head: a QAM flow policy (or BC / CQL variant) on VLA latents. Defaults: RL2-VLA, pi0."""

    algo: str = "qam"
    horizon: int = 4  # H: action-chunk steps the head covers
    action_dims: int = 7  # A: leading action dims the head covers; the rest follow the VLA velocity
    hidden_dim: int = 512
    num_layers: int = 4
    num_critics: int = 10
    critic_layer_norm: bool = True
    discount: float = 0.99
    target_tau: float = 0.005
    pessimism: float = 0.5  # rho in mean - rho * std
    flow_steps: int = 10
    inv_temperature: float = 0.1  # paper: 0.1 for pi0, 0.02 for pi0.5
    lr: float = 3e-4
    grad_clip_norm: float = 1.0  # per network (critic, prior, actor, ...): see NetworkClippedAdamConfig
    # Clip sampled / scored actions to [-c, c] in the base's normalized space, as QAM clips to [-1, 1] (its
    # datasets' actions are bounded by 1). Set 1.0 for a base whose actions are bound-normalized to [-1, 1]
    # (LeRobot's pi0.5: QUANTILES; MIN_MAX); leave None for mean/std-normalized ones (pi0, SmolVLA, the
    # pipeline's base), whose actions exceed 1 and would be cut
    action_clip: float | None = None
    cql_alpha: float = 5.0  # algo=cql: weight of the conservative penalty (V-GPS)
    cql_init_temperature: float = 1.0  # algo=cql: initial SAC entropy temperature (auto-tuned)

    def __post_init__(self) -> None:
        _choice("steering.algo", self.algo, STEERING_ALGOS)
        for name in ("horizon", "action_dims", "hidden_dim", "num_layers", "num_critics", "flow_steps"):
            if getattr(self, name) <= 0:
                raise RL2ConfigError(f"--policy.steering.{name} must be positive, got {getattr(self, name)}.")


@dataclass
class DetectorConfig:
    """The SAFE failure detector on the same latents, with functional conformal bands.

    The bands and the chosen α are learned state: ``rl2-train-detector`` writes them to the checkpoint's
    ``rl2_state.json`` (:mod:`lerobot_rl2.heads.calibration`). ``alpha`` / ``unseen_alpha`` here override the stored
    choices at run time (each must be one of the calibrated α).
    """

    type: str = "lstm"
    hidden_dim: int = 256
    num_layers: int = 1
    lambda_reg: float = 1.0  # SAFE's default; rl2-train-detector sweeps it
    lr: float = 1e-3
    step_agg: str | None = None  # denoising-step aggregation of the detector's latent (None: --policy.latent's)
    # α of the instructions with a band of their own, for all of them (None: the checkpoint's, per instruction)
    alpha: float | None = None
    # α of the combined band, for instructions without a band of their own (None: the checkpoint's)
    unseen_alpha: float | None = None
    band: str = "per_task"  # per_task (falls back to the combined band for unknown instructions) | combined
    # also flag a whole episode whose first-step latent is novel at this α (lerobot_rl2.heads.novelty; None: SAFE alone)
    novelty_alpha: float | None = None

    def __post_init__(self) -> None:
        _choice("detector.type", self.type, DETECTOR_TYPES)
        _choice("detector.band", self.band, ("per_task", "combined"))
        if self.step_agg is not None:
            LatentConfig(step_agg=self.step_agg)  # validates the spec
        for name in ("alpha", "unseen_alpha", "novelty_alpha"):
            a = getattr(self, name)
            if a is not None and (isinstance(a, bool) or not isinstance(a, int | float) or not 0.0 < a < 1.0):
                raise RL2ConfigError(f"--policy.detector.{name} must be in (0, 1), got {a!r}.")


@dataclass
class VerifierConfig:
    """Scores candidate action chunks; the inference loop picks the best."""

    type: str = "critic"
    remote_url: str | None = None  # RoboMonkey-style server, for type=remote
    remote_timeout_s: float = 5.0
    remote_retries: int = 2
    fallback: str | None = None  # e.g. "critic": used (and logged) when the remote server fails
    remote_action_format: str = "first"  # first: each candidate's first action (RoboMonkey); chunk: all of it
    # contrastive (CoVer-style, trained by rl2-train-verifier): sizes of the model stored in the checkpoint
    contrastive_dim: int = 128
    contrastive_image_size: int = 64
    contrastive_history: int = 6  # executed actions before the candidate (RL2-VLA passes <= 6)
    chunk: int = 4  # candidate actions the contrastive verifier looks at
    camera: str = "observation.images.front"

    def __post_init__(self) -> None:
        _choice("verifier.type", self.type, VERIFIER_TYPES)
        _choice("verifier.remote_action_format", self.remote_action_format, ("first", "chunk"))
        if self.fallback is not None:
            _choice("verifier.fallback", self.fallback, ("critic", "random"))
        if self.type == "remote" and not self.remote_url:
            raise RL2ConfigError("--policy.verifier.type=remote needs --policy.verifier.remote_url=http://host:port.")


@dataclass
class SamplingConfig:
    """How candidates are drawn and chosen. Defaults: the paper's pi0 setup (8 prompts x 5 samples)."""

    num_prompts: int = 8  # P: original + P-1 rephrases
    samples_per_prompt: int = 5  # S
    compose_weight: float | None = None  # fixed w; None draws w ~ clip(N(mean, std), 0, 1) per candidate
    compose_weight_mean: float = 0.5
    compose_weight_std: float = 0.25
    selection: str = "hierarchical"  # best prompt by mean score, then best sample; or flat argmax
    # compose_adaptive, observations the detector does not flag: "vanilla" (the base's own single sample of the
    # current instruction, the paper's "falls back to the base VLA action distribution"; no candidates, no verifier)
    # or "rephrase" (plain candidates under the prompt rephrases, the verifier picks: Algorithm 1's else-branch read
    # with the selection step applied to both branches)
    adaptive_fallback: str = "vanilla"
    gripper_dim: int | None = None  # action index of the gripper for the majority vote (None: no vote)
    gripper_threshold: float = 0.0  # gripper values above it count as "closed"
    rbf_scale: float = 20.0  # mode=rbf: strength of the repulsive diversity guidance (VLS)
    rbf_until: float = 0.2  # mode=rbf: guidance while s < rbf_until (the early, noisy flow steps)
    # Autoregressive bases (OpenVLA): compositional steering is Gaussian perturbation (RoboMonkey) — fit a
    # per-dim Gaussian to an equal mix of VLA and steering-head samples, then draw the candidates from it.
    gaussian_initial: int = 9  # samples the Gaussian is fitted to, per prompt (ceil half VLA, the rest head)
    gaussian_samples: int = 32  # M: candidates drawn from it, per prompt

    def __post_init__(self) -> None:
        _choice("sampling.selection", self.selection, SELECTION_RULES)
        _choice("sampling.adaptive_fallback", self.adaptive_fallback, ADAPTIVE_FALLBACKS)
        if self.num_prompts < 1 or self.samples_per_prompt < 1:
            raise RL2ConfigError("--policy.sampling.num_prompts and samples_per_prompt must be >= 1.")
        if self.gaussian_initial < 2 or self.gaussian_samples < 1:
            raise RL2ConfigError("--policy.sampling.gaussian_initial must be >= 2 and gaussian_samples >= 1.")
        if self.compose_weight is not None and not 0.0 <= self.compose_weight <= 1.0:
            raise RL2ConfigError(f"--policy.sampling.compose_weight must be in [0, 1], got {self.compose_weight}.")


@dataclass
class OpenVLAConfig:
    """Options for an autoregressive OpenVLA-style base (``transformers`` model + ``norm_stats`` in its config)."""

    unnorm_key: str | None = None  # which dataset's norm_stats to use; None: the only one there is
    image_key: str | None = None  # camera fed to the VLA; None: the first visual input feature
    prompt_template: str | None = None  # None: OpenVLA's "In: What action should the robot take to {instruction}?"
    temperature: float = 1.0  # sampling temperature of the repeated / rephrase / mixed candidates (vanilla: greedy)
    dtype: str = "auto"  # auto: bfloat16 on CUDA, float32 on CPU

    def __post_init__(self) -> None:
        _choice("openvla.dtype", self.dtype, ("auto", "float32", "bfloat16", "float16"))
        if self.temperature <= 0:
            raise RL2ConfigError("--policy.openvla.temperature must be > 0 (vanilla already decodes greedily).")


@PreTrainedConfig.register_subclass("rl2")
@dataclass
class RL2Config(PreTrainedConfig):
    """RL²: adaptive latent compositional steering of a frozen VLA with test-time scaling."""

    # The frozen base VLA: a local directory or a Hub repo id (pin a revision for reproducibility).
    base_policy_path: str | None = None
    base_policy_revision: str | None = None
    # The frozen flow base's precision: "auto" as its config.json says; "bfloat16" as LeRobot runs pi0 / pi0.5
    # (their dtype=bfloat16: selected params in bf16) and a SmolVLA loaded from its VLM (the VLM in bf16, the expert
    # in fp32); the heads stay fp32. OpenVLA: --policy.openvla.dtype.
    base_dtype: str = "auto"

    mode: str = "vanilla"
    rephrases_path: str | None = None  # YAML/JSON: instruction -> list of rephrases
    # Where inference telemetry goes (e.g. <lerobot-eval output_dir>/rl2_telemetry): one JSON line per replanning
    # step and observation, and a plot per episode batch. None: kept in memory only (policy.telemetry).
    telemetry_dir: str | None = None

    # Training the steering head: latents from the dataset's rl2.* columns (written by rl2-extract-latents)
    # or computed on the fly with the frozen base ("base": slower, same values).
    latent_source: str = "dataset"

    # Mirrors the base (filled from its config.json when left unset).
    chunk_size: int | None = None
    n_action_steps: int | None = None

    latent: LatentConfig = field(default_factory=LatentConfig)
    steering: SteeringConfig = field(default_factory=SteeringConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    verifier: VerifierConfig = field(default_factory=VerifierConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    openvla: OpenVLAConfig = field(default_factory=OpenVLAConfig)
    # Real-time chunking (flow bases): set by lerobot-rollout --inference.type=rtc from its --inference.rtc.* flags.
    rtc_config: RTCConfig | None = None

    # Pass-through: the base's own saved processors normalize inside RL2Policy.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        _choice("mode", self.mode, MODES)
        _choice("latent_source", self.latent_source, ("dataset", "base"))
        _choice("base_dtype", self.base_dtype, BASE_DTYPES)
        if self.base_policy_path and (self.chunk_size is None or self.n_action_steps is None):
            self._fill_from_base()
        if self.chunk_size is not None and self.n_action_steps is not None and self.n_action_steps > self.chunk_size:
            raise RL2ConfigError(
                f"--policy.n_action_steps={self.n_action_steps} exceeds the base's chunk_size={self.chunk_size}."
            )

    def _fill_from_base(self) -> None:
        """Copy chunk_size / n_action_steps from the base's config.json (clear error if unreadable)."""
        from lerobot_rl2.bases.loading import OPENVLA, base_kind, load_base_config, resolve_base_dir

        if base_kind(resolve_base_dir(self.base_policy_path, self.base_policy_revision)) == OPENVLA:
            self.chunk_size = self.chunk_size or 1  # one action per forward pass: replan every step
            self.n_action_steps = self.n_action_steps or 1
            return
        base_cfg, _ = load_base_config(self.base_policy_path, self.base_policy_revision)
        if self.chunk_size is None:
            self.chunk_size = base_cfg.chunk_size
        if self.n_action_steps is None:
            self.n_action_steps = min(base_cfg.n_action_steps, self.chunk_size)

    def require_base(self) -> str:
        """The base reference, or a clear error saying how to set it."""
        if not self.base_policy_path:
            raise RL2ConfigError(
                "rl2 wraps a frozen base VLA: set --policy.base_policy_path=<Hub repo id or local dir> "
                "(and optionally --policy.base_policy_revision=<commit>)."
            )
        return self.base_policy_path

    @property
    def detector_latent(self) -> LatentConfig:
        """The detector's latent: ``--policy.latent`` with the detector's own step aggregation, if any."""
        return LatentConfig(token_agg=self.latent.token_agg, step_agg=self.detector.step_agg or self.latent.step_agg,
                            drop_state_token=self.latent.drop_state_token)  # fmt: skip

    @property
    def observation_delta_indices(self) -> list[int] | None:
        # on-the-fly latents need the observation H frames later (the chunked-TD next state)
        return [0, self.steering.horizon] if self.latent_source == "base" else None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size or 1))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> NetworkClippedAdamConfig:
        return NetworkClippedAdamConfig(lr=self.steering.lr, network_clip_norm=self.steering.grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        """Features come from the dataset/env; the policy checks them against the base at load time."""


def clip_each_group(optimizer: torch.optim.Optimizer, max_norm: float) -> None:
    """Clip the gradient of every parameter group (one per network of the steering head) to ``max_norm``."""
    for group in optimizer.param_groups:
        torch.nn.utils.clip_grad_norm_(group["params"], max_norm, foreach=True)


# one fused kernel for every tensor (CPU and CUDA): the per-tensor update up to float rounding, 4x faster on CPU
ADAM_OPTIONS = {"fused": True}


@OptimizerConfig.register_subclass("rl2_adam")
@dataclass
class NetworkClippedAdamConfig(AdamConfig):
    """Adam with each network's gradient clipped on its own (``network_clip_norm``) just before the step.

    QAM clips the global norm of critic + flow + adjoint gradients. In a short run the critic's gradients grow with
    |Q| and dominate that norm, so a global clip shrinks the flow networks' steps with them (measured on the small
    pipeline's latents, 1000 steps: BC prior sample MSE 0.60 with the global clip vs 0.20 with none). The losses
    already move disjoint networks, so each gets its own clip. LeRobot's global clip stays off
    (``grad_clip_norm=0``: the train loop then only logs the norm); the param groups come from
    :func:`lerobot_rl2.heads.qam.network_param_groups`.
    """

    grad_clip_norm: float = 0.0
    network_clip_norm: float = 1.0

    def build(self, params) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        max_norm = kwargs.pop("network_clip_norm")
        optimizer = torch.optim.Adam(params, **ADAM_OPTIONS, **kwargs)
        if max_norm > 0:
            optimizer.register_step_pre_hook(lambda opt, args, kw: clip_each_group(opt, max_norm))
        return optimizer

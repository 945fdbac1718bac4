"""Algorithm 1 of the RL² paper, one replanning step for any base: gate, candidates, verify, choose, telemetry.

The candidates come from a :class:`CandidateGenerator`: :class:`~lerobot_rl2.inference.flow.FlowCandidates`
composes the steering head's velocity with a flow base's (pi0, pi0.5, SmolVLA),
:class:`~lerobot_rl2.inference.gaussian.GaussianCandidates` perturbs an autoregressive base's samples (OpenVLA).
Everything else is here, once. One replanning step (:meth:`Planner.plan`), for B observations:

1. prompts: the current instruction plus rephrases (P of them; 1 for ``vanilla`` / ``repeated`` / ``rl`` /
   ``concat``, see :func:`candidate_shape`);
2. the generator's *probe* gives the latents: the steering head's observation per prompt and the detector's
   (prompt 0) (line 1);
3. the gate (:meth:`Planner.gate`, lines 2-3): in ``compose_adaptive`` the detector's score against the conformal
   band at this step, per observation (and, with ``--policy.detector.novelty_alpha``, the first step's novelty
   test, which flags a novel episode at every step);
4. the generator's candidates (lines 4-14): the mode's, composed where the gate flags; an unflagged observation
   gets its fallback (``--policy.sampling.adaptive_fallback``: ``vanilla``, the base acting alone with no
   candidates and no verifier, or ``rephrase``'s candidates);
5. the verifier scores the candidates (line 16); selection picks the best prompt by mean score then its best sample
   (``hierarchical``, CoVer-style) or the flat argmax; the gripper is set by majority vote inside the chosen prompt
   group (:func:`choose`, line 17); the winning prompt becomes the instruction of the next step.

**Noise**: every mode advances torch's global RNG exactly as ``vanilla`` does, so an episode the detector never
flags is the ``vanilla`` episode of the same seed (see :mod:`lerobot_rl2.inference.flow`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import Tensor

from lerobot_rl2.configuration_rl2 import RL2Config, SamplingConfig
from lerobot_rl2.heads.verifiers import Verifier, VerifierInput

PLAIN_MODES = ("vanilla", "repeated", "rephrase")
SINGLE_PROMPT_MODES = ("vanilla", "repeated", "rl", "concat")


def candidate_shape(mode: str, sc: SamplingConfig) -> tuple[int, int]:
    """(P prompts, S samples per prompt) of a mode: 1 x 1 for vanilla, 1 x P·S for the single-prompt modes."""
    if mode == "vanilla":
        return 1, 1
    if mode in SINGLE_PROMPT_MODES:
        return 1, sc.num_prompts * sc.samples_per_prompt
    return sc.num_prompts, sc.samples_per_prompt


def falls_back_to_base(cfg: RL2Config) -> bool:
    """Whether ``compose_adaptive``'s unflagged observations act as the base alone (``adaptive_fallback=vanilla``)."""
    return cfg.mode == "compose_adaptive" and cfg.sampling.adaptive_fallback == "vanilla"


def select(scores: Tensor, rule: str) -> tuple[Tensor, Tensor]:
    """(B, P, S) scores → chosen (prompt, sample) per observation."""
    b, _, s = scores.shape
    if rule == "hierarchical":
        p_idx = scores.mean(-1).argmax(-1)
        s_idx = scores[torch.arange(b), p_idx].argmax(-1)
    else:
        flat = scores.reshape(b, -1).argmax(-1)
        p_idx, s_idx = flat // s, flat % s
    return p_idx, s_idx


def gripper_vote(group: Tensor, chosen: Tensor, dim: int, threshold: float) -> Tensor:
    """Majority vote on the gripper inside the chosen prompt group: ``group`` (B, S, chunk, A), ``chosen``
    (B, chunk, A). Per step, if most samples are above ``threshold`` the gripper takes the median of those,
    else of the others (the lower middle value for even counts); a tie keeps the chosen sample's side."""
    g = group[..., dim]  # (B, S, chunk)
    closed = g > threshold
    n_closed, n = closed.sum(1), g.shape[1]
    chosen_closed = chosen[..., dim] > threshold
    side = torch.where(2 * n_closed == n, chosen_closed, 2 * n_closed > n)  # (B, chunk)
    masked = torch.where(closed == side.unsqueeze(1), g, torch.nan)
    out = chosen.clone()
    out[..., dim] = torch.nanmedian(masked, dim=1).values
    return out


def choose(scores: Tensor, actions: Tensor, rule: str, gripper_dim: int | None, gripper_threshold: float
           ) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """Selection (:func:`select`) then the gripper vote inside the chosen prompt group (:func:`gripper_vote`, when
    ``gripper_dim`` is set and there are several samples). ``actions`` (B, P, S, chunk, A) → (B, chunk, A)."""
    p_idx, s_idx = select(scores, rule)
    ar = torch.arange(scores.shape[0])
    chosen = actions[ar, p_idx, s_idx]
    if gripper_dim is not None and actions.shape[2] > 1:
        chosen = gripper_vote(actions[ar, p_idx], chosen, gripper_dim, gripper_threshold)
    return chosen, p_idx, s_idx


@dataclass
class StepTelemetry:
    """What happened at one replanning step, per observation."""

    step: int
    branch: list[str]
    detector_score: list[float | None]
    band: list[float | None]
    prompt: list[str]
    prompt_index: list[int]
    sample_index: list[int]
    spread: list[float]  # mean per-dim std of the candidate chunks
    # "prompts" per observation; "weights" per observation, the VLA weight w of each of its candidates;
    # "candidates_obs0" (N, chunk, A) observation 0's candidates (converted only where telemetry is written / plotted)
    extra: dict[str, Any] = field(default_factory=dict)


def spread(actions: Tensor) -> list[float]:
    """Mean per-dim std over the candidates of each observation ((B, P, S, chunk, A); 0 for one candidate)."""
    flat = actions.flatten(1, 2)
    if flat.shape[1] < 2:
        return [0.0] * flat.shape[0]
    return flat.std(1).mean((-1, -2)).tolist()


@dataclass
class Probe:
    """What a generator learned before any candidate: the latents (``latent`` (B, D) as the steering head sees
    them, ``detector_latent`` (B, D_det), ``per_step`` (steps, B, F): what rl2-collect-rollouts stores) and its
    own state for :meth:`CandidateGenerator.candidates`."""

    latents: dict[str, Tensor]
    state: Any = None


@dataclass
class CandidateGroup:
    """Candidates of some observations of the batch (``rows``), in robot units: ``actions`` (n, P, S, chunk, A),
    ``actions_norm`` the same in the base's normalized space, ``latents`` (n, P, D) the steering head's observation
    per prompt, ``weights`` (n, P·S) each candidate's VLA weight w. ``verify=False``: one candidate each, taken as
    is (the base alone)."""

    rows: list[int]
    actions: Tensor
    weights: Tensor
    actions_norm: Tensor | None = None
    latents: Tensor | None = None
    verify: bool = True


class CandidateGenerator(Protocol):
    """Step 1 and 3 of Algorithm 1 for one kind of base."""

    gripper_dim: int | None
    gripper_threshold: float

    def probe(self, batch: dict[str, Any], prompts: list[list[str]], p: int, s: int, guidance: Any = None
              ) -> Probe: ...  # fmt: skip

    def candidates(self, batch: dict[str, Any], prompts: list[list[str]], probe: Probe, flagged: Tensor
                   ) -> Iterator[CandidateGroup]:  # fmt: skip
        """The groups of candidates, in order; a row in a later group overrides an earlier one. Groups are yielded
        one at a time: each is verified before the next is drawn (the draws stay in one order)."""
        ...


def rows_of(batch: dict[str, Any], idx: list[int], b: int) -> dict[str, Any]:
    """The observations ``idx`` of a batch (tensors and per-observation lists with a leading B); the batch itself
    when ``idx`` is every row in order."""
    if idx == list(range(b)):
        return batch
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == b:
            out[k] = v[idx]
        elif isinstance(v, (list, tuple)) and len(v) == b:
            out[k] = [v[i] for i in idx]
        else:
            out[k] = v
    return out


@dataclass
class Gate:
    """The detector's decision at one step: ``flagged`` (B,) where steering runs, and what the telemetry shows."""

    flagged: Tensor
    branch: list[str]
    scores: list[float | None] = field(default_factory=list)
    band: list[float | None] = field(default_factory=list)


class Planner:
    """Runs one replanning step of Algorithm 1 for a batch of observations, on candidates from ``generator``."""

    def __init__(self, config: RL2Config, generator: CandidateGenerator, verifier: Verifier, detector: Any = None):
        self.cfg = config
        self.generator = generator
        self.verifier = verifier
        self.detector = detector
        self.last_latents: dict[str, Tensor] | None = None  # the last step's probe latents (Probe.latents)
        # (test, α) of the first-step novelty test (lerobot_rl2.heads.novelty), or None: SAFE's band alone
        self.novelty: tuple[Any, float] | None = None
        self._novel: Tensor | None = None  # the episode's novelty flags, from its first step

    @property
    def mode(self) -> str:
        return self.cfg.mode

    def gate(self, e_det: Tensor, band: Tensor | None, b: int, step: int = 0) -> Gate:
        """Lines 2-3: s_t = f_ψ(e_0:t) against the band δ_t, per observation (``compose_adaptive`` only); with a
        novelty test (:attr:`novelty`), an episode whose first step is novel is flagged at every step."""
        if self.mode != "compose_adaptive":
            return Gate(torch.zeros(b, dtype=torch.bool), [self.mode] * b, [None] * b, [None] * b)
        if band is None:
            raise ValueError("compose_adaptive needs the conformal band values of this step")
        device = next(self.detector.parameters()).device
        score = self.detector.step(e_det.to(device)).cpu().reshape(b)
        flagged = score >= band.cpu().reshape(b)
        if self.novelty is not None:
            if step == 0 or self._novel is None or len(self._novel) != b:
                test, alpha = self.novelty
                self._novel = torch.from_numpy(test.flags(e_det.float().cpu().numpy(), alpha))
            flagged = flagged | self._novel
        branch = ["compose" if f else self.cfg.sampling.adaptive_fallback for f in flagged.tolist()]
        return Gate(flagged, branch, [float(v) for v in score], [float(v) for v in band])

    @torch.no_grad()
    def plan(
        self, batch: dict[str, Any], prompts: list[list[str]], step: int, history: Tensor | None = None,
        band: Tensor | None = None, guidance: Any = None,
    ) -> tuple[Tensor, list[int], StepTelemetry]:  # fmt: skip
        """Returns the chosen chunk (B, chunk, A) in robot units, the winning prompt index per observation,
        and the telemetry of this step. ``prompts``: per observation, at least P prompts (current first);
        ``band``: (B,) conformal-band values at this step (``compose_adaptive``); ``guidance``: real-time chunking
        (:class:`~lerobot_rl2.inference.rtc.RTCGuidance`) of every sample the step draws."""
        p, s = candidate_shape(self.mode, self.cfg.sampling)
        prompts = [ps[:p] for ps in prompts]
        b = len(prompts)
        probe = self.generator.probe(batch, prompts, p, s, guidance=guidance)
        self.last_latents = probe.latents
        gate = self.gate(probe.latents["detector_latent"], band, b, step)
        chosen: list[Tensor | None] = [None] * b
        p_idx, s_idx, cands, weights = [0] * b, [0] * b, [None] * b, [None] * b
        for g in self.generator.candidates(batch, prompts, probe, gate.flagged):
            ch, pi, si = choose(self._scores(g, batch, prompts, history, b), g.actions, self.cfg.sampling.selection,
                                self.generator.gripper_dim, self.generator.gripper_threshold)  # fmt: skip
            for j, i in enumerate(g.rows):
                chosen[i], p_idx[i], s_idx[i] = ch[j], int(pi[j]), int(si[j])
                cands[i], weights[i] = g.actions[j].flatten(0, 1), g.weights[j].flatten()
        telemetry = StepTelemetry(
            step=step, branch=gate.branch, detector_score=gate.scores, band=gate.band,
            prompt=[prompts[i][p_idx[i]] for i in range(b)], prompt_index=p_idx, sample_index=s_idx,
            spread=[spread(c[None, None])[0] for c in cands],
            extra={"prompts": prompts, "weights": weights, "candidates_obs0": cands[0]},
        )  # fmt: skip
        return torch.stack(chosen), p_idx, telemetry

    def _scores(self, g: CandidateGroup, batch: dict[str, Any], prompts: list[list[str]], history: Tensor | None,
                b: int) -> Tensor:  # fmt: skip
        """Line 16: the verifier's (n, P, S) scores of a group (zeros for a group taken as is)."""
        if not g.verify:
            return torch.zeros(g.actions.shape[:3])
        gt = batch.get("action") if isinstance(batch.get("action"), Tensor) and batch["action"].dim() == 3 else None
        every = g.rows == list(range(b))
        return self.verifier.score(VerifierInput(
            observation=rows_of(batch, g.rows, b), prompts=[prompts[i] for i in g.rows], actions=g.actions,
            actions_norm=g.actions_norm, latents=g.latents,
            history=None if history is None else (history if every else history[g.rows]),
            ground_truth=None if gt is None else (gt if every else gt[g.rows]),
        ))  # fmt: skip

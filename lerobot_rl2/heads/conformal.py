"""Where the CP band is computed: SAFE's one-sided, time-varying functional conformal band, and the
α-selection heuristic of the RL² paper.

Calibration uses **successful** rollouts only: their failure-score curves (edge-padded to a common
length) are split into D1 (fits the mean curve μ_t and the modulation h_t) and D2 (calibration).
With k = ⌈(|D1| + 1)(1 − α)⌉, h_t is the pointwise max |s_i(t) − μ_t| over the D1 curves whose sup-deviation
is at most the k-th smallest (all of D1 when k > |D1|). The bandwidth is the (1 − α) quantile of
max_t (s_j(t) − μ_t)/h_t over D2, and the band is μ_t + bw·h_t: a fresh successful curve stays under it
everywhere with probability ≈ 1 − α. A rollout is flagged at the first t with s(t) ≥ band(t). Each α's band is
calibrated on its own (h_t and the bandwidth both depend on α), so the bands of two α need not be nested: a larger
α's band may lie above a smaller one's at some steps.

Bands are defined on inference (replanning) steps; :func:`band_at_env_step` reads one at env steps when the
policy replans every ``n_action_steps`` (linear, as RL2-VLA's ``np.interp``). Past its end a band holds its last
value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

COMBINED_BAND = "*"  # key of the band calibrated on every task together (used for unseen / OOD instructions)
COMBINED_GROUP = "combined"  # the alpha sweep's instructions without a band of their own: they share one α
DEFAULT_ALPHAS = tuple(round(a, 2) for a in np.arange(0.05, 0.501, 0.05))


def pad_curves(curves: list[np.ndarray], length: int | None = None) -> np.ndarray:
    """Edge-pad variable-length score curves to (N, length)."""
    length = length or max(len(c) for c in curves)
    return np.stack([np.pad(np.asarray(c, float)[:length], (0, max(0, length - len(c))), mode="edge") for c in curves])


@dataclass
class ConformalBand:
    """A calibrated band μ_t + bw·h_t over ``len(upper)`` steps."""

    alpha: float
    upper: np.ndarray  # (T,)
    mean: np.ndarray = field(repr=False)
    modulation: np.ndarray = field(repr=False)
    bandwidth: float = 0.0

    def at(self, t: int | np.ndarray) -> np.ndarray:
        """Band value at step(s) t (held constant past the calibrated horizon)."""
        return self.upper[np.minimum(np.asarray(t), len(self.upper) - 1)]

    def first_flag(self, scores: np.ndarray) -> int | None:
        """First step where ``scores`` reaches the band, or None."""
        hit = np.flatnonzero(np.asarray(scores) >= self.at(np.arange(len(scores))))
        return int(hit[0]) if hit.size else None

    def to_dict(self) -> dict:
        return {"alpha": self.alpha, "upper": self.upper.tolist(), "mean": self.mean.tolist(),
                "modulation": self.modulation.tolist(), "bandwidth": self.bandwidth}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> ConformalBand:
        return cls(alpha=d["alpha"], upper=np.asarray(d["upper"]), mean=np.asarray(d["mean"]),
                   modulation=np.asarray(d["modulation"]), bandwidth=d["bandwidth"])  # fmt: skip


MIN_CALIBRATION_SUCCESSES = 4  # successful rollouts a band is calibrated from (30 % fit it, 70 % score it)


def calibrate_band(
    success_curves: list[np.ndarray], alpha: float, fit_fraction: float = 0.3, seed: int = 0
) -> ConformalBand:
    """Functional CP band from successful rollouts' score curves (see the module docstring)."""
    if len(success_curves) < MIN_CALIBRATION_SUCCESSES:
        raise ValueError(
            f"calibrating a conformal band needs successful rollouts; got {len(success_curves)} "
            f"(need >= {MIN_CALIBRATION_SUCCESSES}). "
            "Collect more rollouts, or check that the env reports is_success."
        )
    s = pad_curves(success_curves)
    s = s[np.random.default_rng(seed).permutation(len(s))]
    n1 = max(2, round(fit_fraction * len(s)))
    d1, d2 = s[:n1], s[n1:]
    mu = d1.mean(0)
    dev = np.abs(d1 - mu)
    k = math.ceil((n1 + 1) * (1 - alpha))
    if k > n1:
        h = dev.max(0) + 1e-8
    else:
        sup = dev.max(1)
        gamma = np.sort(sup)[k - 1]
        h = dev[sup <= gamma].max(0) + 1e-8
    scores = ((d2 - mu) / h).max(1)
    bw = float(np.quantile(scores, 1 - alpha))
    return ConformalBand(alpha=alpha, upper=mu + bw * h, mean=mu, modulation=h, bandwidth=bw)


def band_at_env_step(values: np.ndarray, t_env: np.ndarray | float, replan_steps: int) -> np.ndarray:
    """Band values ``(..., L)`` on replanning steps (env steps 0, ``replan_steps``, 2·``replan_steps``, ...) read at env
    step(s) ``t_env``: linear between two replanning steps, the last value past the end. The one place a band moves
    between time scales: inference at another replanning rate (``RL2Policy.band_limits``), plots on env steps."""
    values = np.asarray(values)
    length = values.shape[-1]
    pos = np.asarray(t_env, dtype=np.float64) / replan_steps
    lo = np.minimum(np.floor(pos).astype(np.int64), length - 1)
    hi = np.minimum(lo + 1, length - 1)
    frac = np.where(hi > lo, np.minimum(pos - np.floor(pos), 1.0), 0.0).astype(values.dtype)
    with np.errstate(invalid="ignore"):  # an infinite band: inf * 0 where frac is 0, replaced below
        mixed = values[..., lo] * (1 - frac) + values[..., hi] * frac
    return np.where(frac == 0, values[..., lo], mixed)


def band_on_env_steps(band: ConformalBand, n_action_steps: int, episode_length: int | None = None) -> ConformalBand:
    """A band on inference steps stretched to every env step (replanning every ``n_action_steps``)."""
    t_env = np.arange(episode_length or len(band.upper) * n_action_steps)

    def stretch(x: np.ndarray) -> np.ndarray:
        return band_at_env_step(x, t_env, n_action_steps)

    return ConformalBand(alpha=band.alpha, upper=stretch(band.upper), mean=stretch(band.mean),
                         modulation=stretch(band.modulation), bandwidth=band.bandwidth)  # fmt: skip


@dataclass
class DetectionMetrics:
    """Rollout-level detection quality of a band: failure = positive, flagged anywhere = predicted failure."""

    alpha: float
    tpr: float
    tnr: float
    balanced_accuracy: float
    mean_detection_time: float  # first flag / length, averaged over detected failures (1.0 when none)


def evaluate_band(band: ConformalBand, curves: list[np.ndarray], failed: list[bool], detect_by: float = 1.0,
                  ) -> DetectionMetrics:  # fmt: skip
    """TPR (failed rollouts flagged in time), TNR (successful ones never flagged), their mean, timeliness."""
    return metrics_from_flags(band.alpha, [band.first_flag(c) for c in curves], [len(c) for c in curves], failed,
                              detect_by)  # fmt: skip


def metrics_from_flags(
    alpha: float, flags: list[int | None], lengths: list[int], failed: list[bool], detect_by: float = 1.0
) -> DetectionMetrics:
    """:func:`evaluate_band` from each rollout's first flagged step (None: never flagged), e.g. when every rollout
    is checked against its own task's band. A failure counts as detected when flagged within the first
    ``detect_by`` of its steps (1.0: anywhere, SAFE's / the paper's rule; less: only in time for steering to act);
    a success flagged anywhere is a false alarm either way."""
    if not 0.0 < detect_by <= 1.0:
        raise ValueError(f"detect_by must be in (0, 1], got {detect_by}")
    flags = [f if f is None or ok or f < detect_by * n else None
             for f, n, ok in zip(flags, lengths, (not x for x in failed), strict=True)]  # fmt: skip
    fail_idx = [i for i, f in enumerate(failed) if f]
    succ_idx = [i for i, f in enumerate(failed) if not f]
    if not fail_idx or not succ_idx:
        raise ValueError(
            "evaluating a detector needs both failed and successful rollouts "
            f"(got {len(fail_idx)} failed, {len(succ_idx)} successful)"
        )
    tpr = np.mean([flags[i] is not None for i in fail_idx])
    tnr = np.mean([flags[i] is None for i in succ_idx])
    times = [flags[i] / lengths[i] for i in fail_idx if flags[i] is not None]
    return DetectionMetrics(alpha=alpha, tpr=float(tpr), tnr=float(tnr), balanced_accuracy=float((tpr + tnr) / 2),
                            mean_detection_time=float(np.mean(times)) if times else 1.0)  # fmt: skip


def select_alphas(metrics: list[DetectionMetrics], k: int = 3, steering_beats_base: bool = True) -> list[float]:
    """The paper's heuristic: the top-k α by balanced accuracy; ties broken towards the larger α (more
    steering) when the steering head alone beats the base, otherwise towards the smaller α."""
    sign = 1.0 if steering_beats_base else -1.0
    ranked = sorted(metrics, key=lambda m: (-round(m.balanced_accuracy, 9), -sign * m.alpha))
    return [m.alpha for m in ranked[:k]]


def select_swept_alpha(ranked: list[float], success: dict[float, float], steering_beats_base: bool | None) -> float:
    """The heuristic's second half: of the top α (``ranked``, best balanced accuracy first) the one whose
    ``compose_adaptive`` sweep scored best; a tie goes, as the paper breaks ties, to the largest tied α when the
    steering alone (``compose_always``) beat the base (``vanilla``) on the same sweep, to the smallest when it lost,
    and to the better balanced accuracy when they scored the same (``None``)."""
    best = max(success[a] for a in ranked)
    tied = [a for a in ranked if success[a] == best]
    if steering_beats_base is None or len(tied) == 1:
        return tied[0]
    return max(tied) if steering_beats_base else min(tied)


def alpha_groups(tasks: dict[str, str | None], det: dict[str, Any], band_tasks: list[str]
                 ) -> tuple[dict[str, str], dict[str, list[float]]]:  # fmt: skip
    """Which α each task of an α sweep chooses, and from which candidates. ``tasks``: task → its instruction when
    it is an in-domain task, else None; ``det``: the detector report (``top_alphas``, ``top_alphas_per_task``,
    ``top_alphas_unseen``); ``band_tasks``: the instructions with a band of their own. An in-domain task with a band
    of its own chooses that band's α on its own runs (the group is the task; candidates: its top-k by balanced
    accuracy on its own validation rollouts, the pooled ranking where those lack an outcome); every other
    instruction runs the combined band, and they choose its α together (group :data:`COMBINED_GROUP`: the unseen
    wordings, and in-domain tasks without a band of their own). → (task → group, group → candidate α)."""
    top = [float(a) for a in det["top_alphas"]]
    per_task = det.get("top_alphas_per_task", {})
    group, ranked = {}, {}
    for task, instruction in tasks.items():
        if instruction is not None and instruction in band_tasks:
            group[task] = task
            ranked[task] = [float(a) for a in per_task.get(instruction, top)]
        else:
            group[task] = COMBINED_GROUP
            ranked[COMBINED_GROUP] = [float(a) for a in det.get("top_alphas_unseen", top)]
    return group, ranked


def choose_swept_alphas(ranked: dict[str, list[float]], success: dict[str, dict[str, float]]
                        ) -> tuple[dict[str, float], dict[str, bool | None]]:  # fmt: skip
    """Each group's α from its sweep (:func:`select_swept_alpha`: the best success, a tie broken by whether
    ``compose_always`` beat ``vanilla`` on the group's runs). ``success``: group → label (``alpha<α>``, ``vanilla``,
    ``compose_always``) → mean success. → (chosen α per group, whether the steering beat the base per group)."""
    chosen, beats = {}, {}
    for g, m in success.items():
        gain = m["compose_always"] - m["vanilla"]
        beats[g] = None if gain == 0 else bool(gain > 0)
        chosen[g] = select_swept_alpha(ranked[g], {a: m[f"alpha{a}"] for a in ranked[g]}, beats[g])
    return chosen, beats

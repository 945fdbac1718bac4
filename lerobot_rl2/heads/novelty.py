"""Where novelty is tested: a conformal test of the detector's first-step latent against in-domain rollouts.

SAFE's score rises only once an episode goes wrong; an episode whose scene or instruction the base never saw may be
lost before that. The novelty test looks at the first replanning step alone:

- the latents are standardized by the reference set's per-dimension mean and std;
- the *score* of a latent is its mean Euclidean distance to its ``k`` nearest reference latents (first-step
  latents of in-domain rollouts, the detector's train split);
- its conformal *p-value* is ``(1 + #{calibration scores >= score}) / (n + 1)`` over the scores of held-out
  in-domain first steps (the validation split). A fresh in-domain episode gets p ≤ α with probability at most α.

At inference (``--policy.detector.novelty_alpha=α``) an episode whose first step has p ≤ α is flagged for the whole
episode, on top of SAFE's band (:meth:`lerobot_rl2.inference.planner.Planner.gate`). The test is stored with the
bands in ``rl2_state.json`` (:mod:`lerobot_rl2.heads.calibration`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

MIN_NOVELTY_ROLLOUTS = 4  # in-domain rollouts on each side (reference, calibration)


class NoveltyError(ValueError):
    """A novelty test that cannot be fitted or used as asked (the message says what to change)."""


@dataclass
class NoveltyTest:
    """Reference and calibration of the first-step novelty test (see the module doc)."""

    center: np.ndarray  # (D,)
    scale: np.ndarray  # (D,)
    reference: np.ndarray  # (N, D), standardized
    calibration: np.ndarray  # (M,) scores of held-out in-domain first steps, sorted
    k: int = 5

    def score(self, latents: np.ndarray) -> np.ndarray:
        """(B, D) latents → (B,) mean distance to the ``k`` nearest reference latents (standardized space)."""
        x = np.asarray(latents, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.reference.shape[1]:
            raise NoveltyError(f"the novelty test holds {self.reference.shape[1]}-dim latents, got shape {x.shape}: "
                               "the detector's latent changed since rl2-train-detector calibrated it")  # fmt: skip
        x = (x - self.center) / self.scale
        d = np.sqrt(((x[:, None, :] - self.reference[None]) ** 2).sum(-1))
        k = min(self.k, len(self.reference))
        return np.sort(d, axis=1)[:, :k].mean(1)

    def p_value(self, latents: np.ndarray) -> np.ndarray:
        """(B, D) → (B,) conformal p-values: small where a latent is farther from the reference than in-domain."""
        s = self.score(latents)
        above = len(self.calibration) - np.searchsorted(self.calibration, s, side="left")
        return (1.0 + above) / (len(self.calibration) + 1.0)

    def smallest_alpha(self) -> float:
        """The smallest α at which any latent can be flagged: 1 / (n + 1)."""
        return 1.0 / (len(self.calibration) + 1.0)

    def check_alpha(self, alpha: float, where: str) -> float:
        """``alpha`` if it is in [1/(n+1), 1), else a :class:`NoveltyError` naming ``where``."""
        if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0.0 < float(alpha) < 1.0:
            raise NoveltyError(f"{where} must be an α in (0, 1), got {alpha!r}")
        if alpha < self.smallest_alpha() - 1e-12:
            raise NoveltyError(f"{where}={alpha} can never flag: the test was calibrated on {len(self.calibration)} "
                               f"rollouts, so its smallest p-value is {self.smallest_alpha():.3g}. Raise it, or "
                               "calibrate on more in-domain rollouts (rl2-train-detector "
                               "--novelty_rollouts)")  # fmt: skip
        return float(alpha)

    def flags(self, latents: np.ndarray, alpha: float) -> np.ndarray:
        """(B,) bool: the first-step latents whose p-value is at most ``alpha``."""
        return self.p_value(latents) <= alpha + 1e-12

    def to_json(self) -> dict[str, Any]:
        return {"k": self.k, "center": self.center.tolist(), "scale": self.scale.tolist(),
                "reference": self.reference.tolist(), "calibration": self.calibration.tolist()}  # fmt: skip

    @classmethod
    def from_json(cls, data: Any, where: str) -> NoveltyTest:
        """Parse and validate ``rl2_state.json``'s ``detector.novelty`` (``where``: the file, for errors)."""
        if not isinstance(data, dict) or sorted(data) != ["calibration", "center", "k", "reference", "scale"]:
            got = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise NoveltyError(f"{where}: detector.novelty needs k, center, scale, reference, calibration; got {got}")
        try:
            arrays = {n: np.asarray(data[n], dtype=np.float64) for n in ("center", "scale", "reference", "calibration")}
        except (TypeError, ValueError):
            raise NoveltyError(f"{where}: detector.novelty's arrays must hold numbers") from None
        d = arrays["center"].shape
        ok = (len(d) == 1 and arrays["scale"].shape == d and arrays["reference"].ndim == 2
              and arrays["reference"].shape[1:] == d and arrays["calibration"].ndim == 1
              and all(np.isfinite(a).all() for a in arrays.values()) and (arrays["scale"] > 0).all())  # fmt: skip
        if not ok or not isinstance(data["k"], int) or data["k"] < 1:
            raise NoveltyError(f"{where}: detector.novelty must hold finite (D,) center and positive scale, (N, D) "
                               "reference, (M,) calibration and an integer k >= 1")  # fmt: skip
        return cls(k=data["k"], calibration=np.sort(arrays["calibration"]),
                   **{n: arrays[n] for n in ("center", "scale", "reference")})  # fmt: skip


def fit_novelty(reference: np.ndarray, calibration: np.ndarray, k: int = 5) -> NoveltyTest:
    """The test from first-step latents of in-domain rollouts: ``reference`` (N, D) fixes the standardization and
    the neighbours, ``calibration`` (M, D), other rollouts, the scores p-values are counted against."""
    reference, calibration = np.asarray(reference, np.float64), np.asarray(calibration, np.float64)
    for name, a in (("reference", reference), ("calibration", calibration)):
        if a.ndim != 2 or len(a) < MIN_NOVELTY_ROLLOUTS:
            raise NoveltyError(f"the novelty test needs >= {MIN_NOVELTY_ROLLOUTS} {name} rollouts' first-step latents "
                               f"(N, D), got shape {a.shape}: collect more in-domain rollouts")  # fmt: skip
    if reference.shape[1] != calibration.shape[1]:
        raise NoveltyError(f"reference latents are {reference.shape[1]}-dim, calibration {calibration.shape[1]}-dim")
    center = reference.mean(0)
    scale = np.maximum(reference.std(0), 1e-6)
    test = NoveltyTest(center=center, scale=scale, reference=(reference - center) / scale,
                       calibration=np.zeros(0), k=int(k))  # fmt: skip
    test.calibration = np.sort(test.score(calibration))
    return test


def novelty_threshold(test: NoveltyTest, alpha: float) -> float:
    """The score a latent must exceed to be flagged at ``alpha``: the ⌈(1 − α)(n + 1)⌉-th smallest calibration
    score (+inf when that rank exceeds n). :meth:`NoveltyTest.flags` is true exactly when the score is above it."""
    n = len(test.calibration)
    rank = math.ceil((1.0 - alpha) * (n + 1) - 1e-9)
    return float("inf") if rank > n else float(test.calibration[rank - 1])

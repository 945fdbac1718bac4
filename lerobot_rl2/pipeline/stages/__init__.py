"""The pipeline's stages, in order: each a function of the :class:`~lerobot_rl2.pipeline.runner.Pipeline` that
runs the stage's commands and returns what its done file records."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lerobot_rl2.pipeline.stages import alpha, detector, evaluation, training

STAGE_RUNNERS: dict[str, Callable[[Any], dict[str, Any] | None]] = {
    "demos": training.demos, "base": training.base, "latents": training.latents, "steering": training.steering,
    "verifier": training.verifier, "detector": detector.detector, "alpha": alpha.alpha,
    "eval": evaluation.evaluate, "report": evaluation.report,
}  # fmt: skip

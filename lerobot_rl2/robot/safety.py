"""Every command to the arm passes through :class:`ActionLimiter` — **where the safety limits are applied**.

1. non-finite values (NaN, ±inf) are rejected with :class:`UnsafeActionError`: nothing is sent;
2. each joint / the gripper is clamped to the variant's limits;
3. the change from the previous *commanded* target is clamped to ``max_step`` per tick (joints, rad) and
   ``max_gripper_step`` (m), so the commanded trajectory can never jump, whatever the policy outputs.

The reference target starts at the measured position on connect, and is reset to the measured position after
a watchdog hold, so the first command after either can only move one step from where the arm is. A hold is the
driver's own command, not the policy's: it commands the measured position, which may lie more than one step from
the last target while the arm lags it (``PiperXRobot._hold``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class UnsafeActionError(ValueError):
    """An action the driver refuses to send (non-finite values, wrong keys)."""


class ActionLimiter:
    """Clamp to limits, then to a per-tick step from the last commanded target."""

    def __init__(self, joint_limits: np.ndarray, gripper_range: tuple[float, float], max_step: float | Sequence[float],
                 max_gripper_step: float):  # fmt: skip
        self.low = np.r_[joint_limits[:, 0], gripper_range[0]].astype(np.float64)
        self.high = np.r_[joint_limits[:, 1], gripper_range[1]].astype(np.float64)
        steps = np.broadcast_to(np.asarray(max_step, dtype=np.float64), (joint_limits.shape[0],))
        self.max_step = np.r_[steps, max_gripper_step]
        if np.any(self.max_step <= 0) or not np.all(np.isfinite(self.max_step)):
            raise ValueError(f"max step per tick must be positive and finite, got {self.max_step}")
        self.reference: np.ndarray | None = None

    def reset(self, measured: np.ndarray) -> None:
        """Start the commanded trajectory at ``measured`` (clamped into the limits)."""
        self.reference = np.clip(np.asarray(measured, dtype=np.float64), self.low, self.high)

    def __call__(self, target: Sequence[float]) -> np.ndarray:
        """The safe command for ``target`` (7 values: 6 joints rad + gripper m); updates the reference."""
        if self.reference is None:
            raise RuntimeError("ActionLimiter.reset(measured) must be called before the first command")
        t = np.asarray(target, dtype=np.float64)
        if t.shape != self.low.shape:
            raise UnsafeActionError(f"expected {self.low.shape[0]} action values, got shape {t.shape}")
        bad = [i for i, v in enumerate(t) if not math.isfinite(v)]
        if bad:
            raise UnsafeActionError(
                f"action has non-finite values at indices {bad} ({t.tolist()}): refusing to send it; the arm keeps "
                "its last target. Check the policy's output (normalization stats, NaN in the observation)."
            )
        t = np.clip(t, self.low, self.high)
        t = np.clip(t, self.reference - self.max_step, self.reference + self.max_step)
        self.reference = t
        return t.copy()

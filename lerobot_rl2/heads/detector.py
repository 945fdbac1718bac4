"""The failure detector: SAFE's per-step failure score on VLA latents, run incrementally at inference.

- :class:`LSTMDetector` — latent → ``nn.LSTM`` (256 hidden, 1 layer) → linear → sigmoid: a failure score
  per step (failure = the positive class). At inference it is **incremental**: :meth:`FailureDetector.step`
  carries the recurrent state, so step t costs the same at t = 500 as at t = 1 (RL2-VLA re-runs the LSTM
  over the whole history at every step); :meth:`FailureDetector.reset` clears it per episode.
- :class:`MLPDetector` — the per-step MLP baseline (no memory).
- :func:`detector_loss` — SAFE's loss: per-step BCE, per-rollout mean over valid steps, inverse class-frequency
  weights for failed / successful rollouts, and L2 regularisation λ_reg on non-bias weights.

Batches are padded sequences: ``latents`` (B, T, D), ``mask`` (B, T) true on valid steps, ``failed`` (B,).
The conformal band lives in :mod:`lerobot_rl2.heads.conformal`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_rl2.configuration_rl2 import DetectorConfig


class FailureDetector(nn.Module):
    """Common interface: ``forward`` scores whole sequences; ``step`` scores one step incrementally."""

    def forward(self, latents: Tensor) -> Tensor:
        """(B, T, D) → failure scores in (0, 1), (B, T)."""
        raise NotImplementedError

    def step(self, latent: Tensor) -> Tensor:
        """(B, D) → score of this step (B,), given all steps since :meth:`reset`."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget the episode (call at every env reset)."""


class LSTMDetector(FailureDetector):
    """SAFE's LSTM detector."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_layers: int = 1):
        super().__init__()
        self.lstm = nn.LSTM(input_dim, hidden_dim, num_layers=num_layers, batch_first=True)
        self.head = nn.Linear(hidden_dim, 1)
        self._state: tuple[Tensor, Tensor] | None = None

    def forward(self, latents: Tensor) -> Tensor:
        out, _ = self.lstm(latents)
        return torch.sigmoid(self.head(out)).squeeze(-1)

    def step(self, latent: Tensor) -> Tensor:
        if self._state is not None and self._state[0].shape[1] != latent.shape[0]:
            raise ValueError("batch size changed mid-episode; call reset() first")
        out, self._state = self.lstm(latent.unsqueeze(1), self._state)
        return torch.sigmoid(self.head(out[:, 0])).squeeze(-1)

    def reset(self) -> None:
        self._state = None


class MLPDetector(FailureDetector):
    """Per-step MLP baseline: each step scored from its own latent."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_layers: int = 2):
        super().__init__()
        layers: list[nn.Module] = []
        d = input_dim
        for _ in range(num_layers):
            layers += [nn.Linear(d, hidden_dim), nn.ReLU()]
            d = hidden_dim
        layers.append(nn.Linear(d, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, latents: Tensor) -> Tensor:
        return torch.sigmoid(self.net(latents)).squeeze(-1)

    def step(self, latent: Tensor) -> Tensor:
        return self(latent.unsqueeze(1))[:, 0]


def make_detector(cfg: DetectorConfig, input_dim: int) -> FailureDetector:
    """``--policy.detector.type``: ``lstm`` (SAFE) or ``mlp`` (per-step baseline)."""
    if cfg.type == "lstm":
        return LSTMDetector(input_dim, cfg.hidden_dim, cfg.num_layers)
    return MLPDetector(input_dim, cfg.hidden_dim)


def class_weights(failed: Tensor) -> tuple[float, float]:
    """SAFE's inverse class-frequency weights (W_fail, W_succ) with freq = (count + 1) / N."""
    n = failed.numel()
    n_fail = float(failed.sum())
    return n / (n_fail + 1.0), n / (n - n_fail + 1.0)


def detector_loss(
    model: FailureDetector, latents: Tensor, mask: Tensor, failed: Tensor, lambda_reg: float,
    weights: tuple[float, float] | None = None,
) -> tuple[Tensor, dict[str, float]]:  # fmt: skip
    """Σ_rollouts W_class · mean_t BCE(p_t, failed) / B  +  λ_reg · Σ_{non-bias} ‖w‖²."""
    scores = model(latents).clamp(1e-6, 1 - 1e-6)
    target = failed.float().unsqueeze(1).expand_as(scores)
    bce = nn.functional.binary_cross_entropy(scores, target, reduction="none")
    m = mask.float()
    per_rollout = (bce * m).sum(1) / m.sum(1).clamp(min=1.0)
    w_fail, w_succ = weights or class_weights(failed)
    w = torch.where(failed.bool(), torch.tensor(w_fail), torch.tensor(w_succ)).to(per_rollout)
    monitor = (w * per_rollout).sum() / failed.numel()
    reg = sum((p**2).sum() for n, p in model.named_parameters() if "bias" not in n)
    loss = monitor + lambda_reg * reg
    return loss, {"detector_bce": monitor.item(), "detector_reg": float(reg.detach())}

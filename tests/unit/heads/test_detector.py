"""Failure detector and conformal band: coverage, separation, incremental == full, α selection."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from lerobot_rl2.configuration_rl2 import DetectorConfig
from lerobot_rl2.heads.conformal import (
    ConformalBand,
    DetectionMetrics,
    band_on_env_steps,
    calibrate_band,
    evaluate_band,
    select_alphas,
    select_swept_alpha,
)
from lerobot_rl2.heads.detector import LSTMDetector, MLPDetector, detector_loss, make_detector


def _success_curves(rng, n, t=40):
    """Scores of successful rollouts: a rising mean curve, a per-rollout offset and AR(1) noise."""
    base = 0.2 + 0.3 * np.linspace(0, 1, t) ** 2
    out = []
    for _ in range(n):
        e = np.zeros(t)
        for i in range(1, t):
            e[i] = 0.8 * e[i - 1] + 0.05 * rng.normal()
        out.append(base + 0.05 * rng.normal() + e)
    return out


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_band_coverage_holds_empirically(alpha):
    rng = np.random.default_rng(0)
    coverage = []
    for draw in range(200):
        band = calibrate_band(_success_curves(rng, 100), alpha, seed=draw)
        fresh = _success_curves(rng, 200)
        coverage.append(np.mean([band.first_flag(c) is None for c in fresh]))
    assert np.mean(coverage) >= 1 - alpha - 0.03, (alpha, np.mean(coverage))
    assert np.mean(coverage) <= 1 - alpha + 0.06  # and the band is not trivially wide


def _rollouts(rng, n, t=30, d=8):
    """Latent sequences: failures drift along a fixed direction from a random onset on."""
    direction = np.eye(d)[0]
    x, failed = [], []
    for i in range(n):
        f = i % 2 == 0
        seq = rng.normal(size=(t, d)) * 0.5
        if f:
            onset = rng.integers(5, 15)
            seq[onset:] += np.outer(np.linspace(0, 2, t - onset), direction)
        x.append(seq)
        failed.append(f)
    return torch.tensor(np.stack(x), dtype=torch.float32), torch.tensor(failed)


def _train(model, x, failed, epochs=200, lr=3e-3, lambda_reg=1e-4):
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    mask = torch.ones(x.shape[:2], dtype=torch.bool)
    for _ in range(epochs):
        loss, _ = detector_loss(model, x, mask, failed, lambda_reg)
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_lstm_separates_success_and_failure():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    x, failed = _rollouts(rng, 200)
    model = LSTMDetector(8, hidden_dim=32)
    _train(model, x[:120], failed[:120], epochs=150, lambda_reg=1e-2)  # 60 / 40 split, as in the paper
    with torch.no_grad():
        scores = model(x[120:])[:, -1].numpy()
    assert roc_auc_score(failed[120:].numpy(), scores) > 0.95


def test_incremental_scoring_equals_full_sequence():
    torch.manual_seed(0)
    model = LSTMDetector(8, hidden_dim=16)
    x = torch.randn(3, 50, 8)
    with torch.no_grad():
        full = model(x)
        model.reset()
        inc = torch.stack([model.step(x[:, t]) for t in range(50)], dim=1)
        model.reset()
        again = model.step(x[:, 0])
    torch.testing.assert_close(inc, full, atol=1e-6, rtol=0)
    torch.testing.assert_close(again, full[:, 0], atol=1e-6, rtol=0)  # reset() really forgets


def test_mlp_baseline_and_factory():
    assert isinstance(make_detector(DetectorConfig(type="mlp"), 4), MLPDetector)
    assert isinstance(make_detector(DetectorConfig(type="lstm"), 4), LSTMDetector)
    m = MLPDetector(4, hidden_dim=8)
    x = torch.randn(2, 5, 4)
    with torch.no_grad():
        torch.testing.assert_close(m.step(x[:, 3]), m(x)[:, 3])


def test_loss_weights_classes_and_regularizes():
    torch.manual_seed(0)
    model = LSTMDetector(4, hidden_dim=8)
    x, mask = torch.randn(6, 5, 4), torch.ones(6, 5, dtype=torch.bool)
    failed = torch.tensor([1, 0, 0, 0, 0, 0])
    loss0, _info0 = detector_loss(model, x, mask, failed, lambda_reg=0.0)
    loss1, info1 = detector_loss(model, x, mask, failed, lambda_reg=1.0)
    assert loss1 > loss0 and info1["detector_reg"] > 0
    reg = sum((p**2).sum() for n, p in model.named_parameters() if "bias" not in n)
    torch.testing.assert_close(loss1 - loss0, reg)


def test_alpha_selection_ties_follow_the_paper():
    ms = [DetectionMetrics(a, 0, 0, b, 0.5) for a, b in [(0.05, 0.8), (0.1, 0.9), (0.15, 0.9), (0.2, 0.85), (0.3, 0.9)]]
    assert select_alphas(ms, k=3, steering_beats_base=True) == [0.3, 0.15, 0.1]
    assert select_alphas(ms, k=3, steering_beats_base=False) == [0.1, 0.15, 0.3]
    assert select_alphas(ms, k=4, steering_beats_base=False)[-1] == 0.2


def test_swept_alpha_takes_the_best_and_breaks_ties_by_steering_vs_base():
    ranked = [0.1, 0.25, 0.3]  # best balanced accuracy first
    assert select_swept_alpha(ranked, {0.1: 30.0, 0.25: 35.0, 0.3: 32.5}, steering_beats_base=False) == 0.25
    tie = {0.1: 35.0, 0.25: 30.0, 0.3: 35.0}
    assert select_swept_alpha(ranked, tie, steering_beats_base=True) == 0.3  # more steering
    assert select_swept_alpha(ranked, tie, steering_beats_base=False) == 0.1  # less
    assert select_swept_alpha([0.3, 0.1, 0.25], tie, steering_beats_base=None) == 0.3  # balanced accuracy


def test_evaluate_band_metrics_and_errors():
    band = ConformalBand(alpha=0.1, upper=np.full(10, 0.5), mean=np.zeros(10), modulation=np.ones(10))
    curves = [np.r_[np.zeros(5), np.ones(5)], np.zeros(10), np.zeros(10), np.ones(10)]
    m = evaluate_band(band, curves, [True, True, False, False])
    assert (m.tpr, m.tnr, m.balanced_accuracy) == (0.5, 0.5, 0.5)
    assert m.mean_detection_time == pytest.approx(0.5)
    with pytest.raises(ValueError, match="both failed and successful"):
        evaluate_band(band, curves, [False] * 4)
    with pytest.raises(ValueError, match="needs successful rollouts"):
        calibrate_band([np.zeros(5)] * 2, 0.1)


def test_detect_by_counts_only_failures_flagged_in_time():
    band = ConformalBand(alpha=0.1, upper=np.full(10, 0.5), mean=np.zeros(10), modulation=np.ones(10))
    late_fail, early_fail = np.r_[np.zeros(7), np.ones(3)], np.r_[np.zeros(2), np.ones(8)]
    late_false_alarm, clean = np.r_[np.zeros(8), np.ones(2)], np.zeros(10)
    curves, failed = [late_fail, early_fail, late_false_alarm, clean], [True, True, False, False]
    anywhere = evaluate_band(band, curves, failed)
    in_time = evaluate_band(band, curves, failed, detect_by=0.5)
    assert (anywhere.tpr, anywhere.tnr) == (1.0, 0.5)
    assert (in_time.tpr, in_time.tnr) == (0.5, 0.5)  # the late detection no longer counts; the false alarm still does
    assert in_time.mean_detection_time == pytest.approx(0.2) and anywhere.mean_detection_time == pytest.approx(0.45)
    with pytest.raises(ValueError, match="detect_by"):
        evaluate_band(band, curves, failed, detect_by=0.0)


def test_band_stretched_to_env_steps():
    rng = np.random.default_rng(1)
    band = calibrate_band(_success_curves(rng, 20, t=10), 0.1)
    env = band_on_env_steps(band, n_action_steps=4, episode_length=40)
    assert env.upper.shape == (40,)
    np.testing.assert_allclose(env.upper[::4], band.upper)
    assert ConformalBand.from_dict(band.to_dict()).upper.tolist() == band.upper.tolist()


def test_band_read_at_env_steps_is_linear_clamped_and_keeps_an_infinite_band():
    from lerobot_rl2.heads.conformal import band_at_env_step

    values = np.array([[0.0, 10.0, 20.0], [np.inf, np.inf, np.inf]], dtype=np.float32)
    np.testing.assert_array_equal(band_at_env_step(values, 7, 5), [14.0, np.inf])  # 2/5 of the way from 10 to 20
    np.testing.assert_array_equal(band_at_env_step(values, 10, 5), [20.0, np.inf])
    np.testing.assert_array_equal(band_at_env_step(values, 100, 5), [20.0, np.inf])  # past the end: the last value
    t = np.arange(15)
    np.testing.assert_allclose(band_at_env_step(values[0], t, 5), np.interp(t, [0, 5, 10], values[0]), rtol=1e-6)

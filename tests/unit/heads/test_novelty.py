"""The first-step novelty test: known p-values, the threshold it implies, coverage on fresh in-domain latents,
its place in rl2_state.json, and the errors a bad test or α gets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lerobot_rl2.heads.calibration import CalibrationError, RL2State, make_calibration
from lerobot_rl2.heads.novelty import NoveltyError, NoveltyTest, fit_novelty, novelty_threshold


def _one_dim() -> NoveltyTest:
    # reference ±1 (mean 0, std 1: standardizing leaves it as is); k = 1: the score is the distance to -1 or 1
    test = fit_novelty(np.array([[-1.0], [1.0], [-1.0], [1.0]]), np.array([[0.0], [1.5], [3.0], [-4.0], [2.0]]), k=1)
    return test


def test_p_values_count_calibration_scores_at_least_as_large():
    test = _one_dim()
    np.testing.assert_allclose(test.calibration, [0.5, 1.0, 1.0, 2.0, 3.0])
    # score 1 (x = 0): four calibration scores >= 1 -> (1 + 4) / 6; score 9: none -> 1/6; score 2: two -> 3/6
    np.testing.assert_allclose(test.p_value(np.array([[0.0], [10.0], [-3.0]])), [5 / 6, 1 / 6, 3 / 6])
    assert test.smallest_alpha() == pytest.approx(1 / 6)
    assert test.flags(np.array([[0.0], [10.0], [-3.0]]), 0.5).tolist() == [False, True, True]


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2, 0.25, 0.5])
def test_flags_are_exactly_the_scores_above_the_threshold(alpha):
    rng = np.random.default_rng(0)
    test = fit_novelty(rng.normal(size=(30, 4)), rng.normal(size=(39, 4)))
    x = rng.normal(size=(500, 4)) * 1.5
    threshold = novelty_threshold(test, alpha)
    np.testing.assert_array_equal(test.flags(x, alpha), test.score(x) > threshold)


def test_fresh_in_domain_latents_are_flagged_at_alpha_on_average_and_shifted_ones_always():
    """Conformal validity is marginal over the calibration draw: averaged over 200 draws (n = 99, so (n + 1)·α is a
    whole number and P(p <= α) is α exactly) the share of fresh in-domain latents flagged is α."""
    rng = np.random.default_rng(1)
    rates = []
    for _ in range(200):
        test = fit_novelty(rng.normal(size=(100, 8)), rng.normal(size=(99, 8)))
        rates.append(test.flags(rng.normal(size=(200, 8)), 0.1).mean())
    assert abs(np.mean(rates) - 0.1) < 0.01  # the std of this mean is about 0.0023
    assert test.flags(rng.normal(size=(500, 8)) + 3.0, 0.1).all()


def test_the_test_round_trips_through_rl2_state(tmp_path):
    rng = np.random.default_rng(2)
    test = fit_novelty(rng.normal(size=(10, 3)), rng.normal(size=(10, 3)), k=3)
    cal = make_calibration({"*": {0.1: np.zeros(4)}}, replan_steps=5)
    cal.novelty = test
    RL2State(detector=cal).save(tmp_path)
    back = RL2State.load(tmp_path).detector.novelty
    x = rng.normal(size=(50, 3))
    np.testing.assert_array_equal(back.p_value(x), test.p_value(x))
    assert back.k == 3
    # a calibration without a test writes no key: files of earlier checkpoints stay as they were
    RL2State(detector=make_calibration({"*": {0.1: np.zeros(4)}}, replan_steps=5)).save(tmp_path)
    assert "novelty" not in json.loads((tmp_path / "rl2_state.json").read_text())["detector"]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda n: n.pop("k"), "needs k, center, scale, reference, calibration"),
        (lambda n: n.update(scale=[0.0, 1.0, 1.0]), "positive scale"),
        (lambda n: n.update(reference=[[1.0, 2.0]] * 10), r"\(N, D\) reference"),
        (lambda n: n.update(calibration=[float("nan")] * 10), "finite"),
        (lambda n: n.update(k=0), "integer k >= 1"),
        (lambda n: n.update(center=["a", "b", "c"]), "arrays must hold numbers"),
    ],
)
def test_a_bad_test_in_rl2_state_names_the_file_and_field(tmp_path, edit, message):
    rng = np.random.default_rng(3)
    cal = make_calibration({"*": {0.1: np.zeros(4)}}, replan_steps=5)
    cal.novelty = fit_novelty(rng.normal(size=(10, 3)), rng.normal(size=(10, 3)))
    RL2State(detector=cal).save(tmp_path)
    data = json.loads((tmp_path / "rl2_state.json").read_text())
    edit(data["detector"]["novelty"])
    (tmp_path / "rl2_state.json").write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=message) as e:
        RL2State.load(tmp_path)
    assert "rl2_state.json: detector.novelty" in str(e.value)


def test_bad_fits_alphas_and_latents_get_what_to_do():
    rng = np.random.default_rng(4)
    with pytest.raises(NoveltyError, match=r"needs >= 4 calibration rollouts' first-step latents"):
        fit_novelty(rng.normal(size=(10, 3)), rng.normal(size=(3, 3)))
    with pytest.raises(NoveltyError, match="reference latents are 3-dim, calibration 2-dim"):
        fit_novelty(rng.normal(size=(10, 3)), rng.normal(size=(10, 2)))
    test = fit_novelty(rng.normal(size=(10, 3)), rng.normal(size=(9, 3)))
    with pytest.raises(NoveltyError, match=r"=0.05 can never flag: .* calibrated on 9 rollouts.*--novelty_rollouts"):
        test.check_alpha(0.05, "--policy.detector.novelty_alpha")
    assert test.check_alpha(0.1, "x") == 0.1
    with pytest.raises(NoveltyError, match="holds 3-dim latents, got shape"):
        test.score(rng.normal(size=(2, 4)))

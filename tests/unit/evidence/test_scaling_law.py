"""The scaling-law pieces with known answers: the NRMSE of eq. 1, the exp(a·N^b) fit, the P x S split."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_rl2.evidence.scaling_law import fit_exp_power_law, nrmse, split_for


def test_nrmse_is_eq1_over_the_flattened_chunk():
    gt = torch.zeros(2, 3, 2)
    a = torch.zeros(2, 3, 2)
    a[0, :, 0] = 1.0  # tuple 0: dim 0 off by 1 everywhere (range 2), dim 1 exact
    scale = torch.tensor([[2.0, 1.0]] * 3)
    got = nrmse(a, gt, scale)
    assert got[0] == pytest.approx(np.sqrt(0.5 * 0.25)) and got[1] == 0.0


@pytest.mark.parametrize(("a", "b"), [(-0.8, 0.07), (-1.5, 0.3), (-0.3, -0.05)])
def test_exp_power_law_fit_recovers_known_parameters(a, b):
    n = np.array([1, 2, 4, 8, 16, 32, 64])
    fit = fit_exp_power_law(n, np.exp(a * n**b))
    assert fit["a"] == pytest.approx(a, abs=2e-3) and fit["b"] == pytest.approx(b, abs=2e-3) and fit["r2"] > 0.999
    noisy = np.exp(a * n**b) * np.exp(np.random.default_rng(0).normal(0, 0.01, len(n)))
    assert fit_exp_power_law(n, noisy)["b"] == pytest.approx(b, abs=0.05)


def test_prompt_split_uses_as_many_prompts_as_divide_n():
    assert split_for(1, 8) == (1, 1) and split_for(8, 8) == (8, 1) and split_for(64, 8) == (8, 8)
    assert split_for(12, 8) == (6, 2) and split_for(7, 8) == (7, 1) and split_for(7, 4) == (1, 7)

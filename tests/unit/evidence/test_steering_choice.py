"""``scripts/steering_choice.py``: the chosen candidate's VLA weight, its rank among its step's candidates, and the
steered episodes' success by the weight chosen at their first flagged step; Fisher's exact test it reports."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from lerobot_rl2.evidence.stats import fisher_exact

REPO = Path(__file__).resolve().parents[3]


def _script():
    spec = importlib.util.spec_from_file_location("steering_choice", REPO / "scripts" / "steering_choice.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def _step(weights: list[float], prompt: int, sample: int) -> dict:
    return {"branch": "compose", "weights": weights, "prompt_index": prompt, "sample_index": sample}


def test_the_chosen_candidate_is_found_prompt_after_prompt_and_ranked_by_its_weight():
    sc = _script()
    w = [0.9, 0.1, 0.4, 0.7, 0.0, 0.7]  # P = 2 prompts x S = 3 samples
    assert sc.step_choice(_step(w, 1, 0), 3) == (0.7, pytest.approx(2.8 / 6), pytest.approx((3 + 0.5) / 5))
    assert sc.step_choice(_step(w, 0, 1), 3)[0] == 0.1 and sc.step_choice(_step(w, 0, 1), 3)[2] == pytest.approx(0.2)
    assert sc.step_choice(_step(w, 0, 0), 3)[2] == 1.0  # the least steered of all
    with pytest.raises(ValueError, match="6 candidate weights are not P x S with S = 4"):
        sc.step_choice(_step(w, 0, 0), 4)


def test_the_summary_bins_the_episodes_by_the_weight_chosen_at_their_first_flagged_step():
    sc = _script()
    low, high = [0.1, 0.9], [0.8, 0.2]  # S = 2: sample 0 is chosen at every step
    episodes = [
        {"split": "ood", "success": False, "steps": [_step(low, 0, 0), _step(high, 0, 0)]},  # first w 0.1
        {"split": "ood", "success": True, "steps": [_step(high, 0, 0)]},  # first w 0.8
        {"split": "ood", "success": True, "steps": [_step(high, 0, 0), _step(low, 0, 0)]},  # first w 0.8
        {"split": "ood", "success": True, "steps": []},  # never steered: left out
        {"split": "in_domain", "success": True, "steps": []},
    ]
    out = sc.choice_summary(episodes, 2)
    ood = out["ood"]
    assert (ood["episodes"], ood["steps"]) == (3, 5)
    assert ood["chosen_w"] == pytest.approx((0.1 + 0.8 + 0.8 + 0.8 + 0.1) / 5, abs=1e-3)
    assert ood["candidates_w"] == pytest.approx(0.5) and ood["chosen_rank"] == pytest.approx(3 / 5)
    assert [b["episodes"] for b in ood["by_first_w"]] == [1, 0, 0, 2]
    assert ood["by_first_w"][0]["success"] == 0.0 and ood["by_first_w"][3]["success"] == 100.0
    assert ood["by_first_w"][1] == {"w": [0.25, 0.5], "episodes": 0, "success": None, "interval": None}
    assert ood["first_w_below_half"]["episodes"] == 1 and ood["first_w_from_half"]["success"] == 100.0
    assert ood["p_below_against_from_half"] == pytest.approx(fisher_exact(0, 1, 2, 2), abs=1e-4)
    assert out["in_domain"] == {"episodes": 0, "steps": 0}


def test_fisher_exact_gives_the_known_two_sided_p_values():
    assert fisher_exact(1, 4, 3, 4) == pytest.approx(0.4857142857)  # the 2 x 2 table [[1, 3], [3, 1]]
    assert fisher_exact(0, 5, 5, 5) == pytest.approx(2 / 252)
    assert fisher_exact(3, 10, 3, 10) == 1.0
    assert fisher_exact(117, 567, 289, 986) < 1e-3  # large counts: exact integers, no overflow
    with pytest.raises(ValueError, match=r"fisher_exact\(5, 4, 1, 4\): need n >= 1"):
        fisher_exact(5, 4, 1, 4)

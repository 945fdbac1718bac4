"""The scaling-law pieces with known answers (the NRMSE of eq. 1, the exp(a·N^b) fit, the P x S split, the history
windows) and the study on a tiny policy: the oracle and a second verifier rank the same candidates, each tuple with
its own history."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_batch
from torch import Tensor

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
from lerobot_rl2.evidence.scaling_law import (
    ScalingLawResult,
    fit_exp_power_law,
    history_groups,
    nrmse,
    paired_picks,
    run_scaling_law,
    split_for,
    split_history,
)
from lerobot_rl2.heads.verifiers import OracleVerifier, Verifier, VerifierInput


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


def test_history_windows_split_into_the_episodes_own_actions_and_the_chunk():
    actions = torch.arange(2 * 5, dtype=torch.float32).reshape(2, 5, 1)  # history 3 + chunk 2
    is_pad = torch.tensor([[True, True, False, False, False], [False, False, False, False, True]])
    history, history_len, chunk = split_history(actions, is_pad, 3)
    assert history_len.tolist() == [1, 3]  # tuple 0 is its episode's 2nd frame; tuple 1's padding is in its chunk
    assert torch.equal(history, actions[:, :3]) and torch.equal(chunk, actions[:, 3:])
    with pytest.raises(ValueError, match="hold no chunk after a history of 5"):
        split_history(actions, is_pad, 5)


def test_tuples_are_grouped_by_history_length_with_the_valid_part_only():
    hist = torch.arange(4 * 3, dtype=torch.float32).reshape(4, 3, 1)
    groups = history_groups({"task": ["t"] * 4, "history": hist, "history_len": torch.tensor([0, 3, 1, 3])})
    assert [rows for rows, _ in groups] == [[0], [2], [1, 3]]
    assert groups[0][1] is None  # no executed action yet: inference passes no history
    assert torch.equal(groups[1][1], hist[[2], 2:]) and torch.equal(groups[2][1], hist[[1, 3]])
    assert history_groups({"task": ["t"] * 2}) == [([0, 1], None)]


REPO = Path(__file__).resolve().parents[3]
TASK = "pick up the red cube and put it in the toolbox"
REPHRASES = {TASK: ["grab the red block and drop it into the toolbox", "move the red cube to the toolbox",
                    "put the red cube inside the tool box"]}  # fmt: skip


class _Spy(Verifier):
    """Prefers the candidate farthest from the ground truth, and records the history of every call."""

    name = "spy"

    def __init__(self):
        self.calls: list[tuple[int, Tensor | None]] = []

    def score(self, inp: VerifierInput) -> Tensor:
        self.calls.append((inp.actions.shape[0], inp.history))
        return -OracleVerifier().score(inp)


@pytest.fixture(scope="module")
def study(tiny_base_dirs, tmp_path_factory):
    f = tmp_path_factory.mktemp("reph") / "rephrases.json"
    f.write_text(json.dumps(REPHRASES))
    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), mode="repeated", rephrases_path=str(f),
                    push_to_hub=False)  # fmt: skip
    cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
    policy = RL2Policy(cfg).eval()
    pre, _ = make_rl2_pre_post_processors(policy.config)
    batch = pre(make_batch(6, task=TASK))
    a = policy.config.output_features["action"].shape[0]
    g = torch.Generator().manual_seed(3)
    batch["action"] = torch.randn(6, policy.config.chunk_size, a, generator=g)
    batch["history"] = torch.randn(6, 4, a, generator=g)
    batch["history_len"] = torch.tensor([0, 4, 2, 4, 0, 4])
    return policy, batch


def test_the_oracle_as_verifier_picks_what_the_oracle_picks_among_the_redrawn_candidates(study):
    policy, batch = study
    own = policy._planner.verifier
    res = run_scaling_law(policy, batch, [1, 2, 4], ["repeated", "rephrase", "rl2"], 2, max_prompts=2,
                          verifier=OracleVerifier())  # fmt: skip
    assert res.verifier == "oracle" and res.verifier_curves == res.curves  # the same candidates for both rankers
    # N = 1 is a fresh sample, not the one that chose the sets (its error on the failure tuples is extreme by choice)
    fresh, chose = res.tuple_errors["oracle"]["repeated"]["failure"][0], res.base_nrmse[res.failure]
    assert not np.allclose(fresh, chose, atol=1e-5)
    assert policy._planner.verifier is own and policy.config.mode == "vanilla"  # the policy is left as it was
    plain = run_scaling_law(policy, {k: v for k, v in batch.items() if not k.startswith("history")}, [1, 2],
                            ["repeated"], 2)  # fmt: skip
    assert plain.verifier is None and plain.verifier_curves is None and len(plain.curves["repeated"]["failure"]) == 2


def test_a_verifier_ranks_each_history_group_with_its_own_history(study):
    policy, batch = study
    spy = _Spy()
    res = run_scaling_law(policy, batch, [1, 4], ["repeated"], 2, verifier=spy)
    # per plan call: rows 0, 4 without history, row 2 with its last 2 actions, rows 1, 3, 5 with all 4
    seen = [(n, None if h is None else h.shape[1]) for n, h in spy.calls]
    assert seen == [(2, None), (1, 2), (3, 4)] * 2  # N = 1, then N = 4
    assert torch.equal(spy.calls[1][1], batch["history"][[2], 2:]) and torch.equal(
        spy.calls[2][1], batch["history"][[1, 3, 5]]
    )
    for which in ("failure", "success"):
        oracle, picked = res.curves["repeated"][which], res.verifier_curves["repeated"][which]
        assert picked[0] == oracle[0]  # one candidate: nothing to choose
        assert picked[1] > oracle[1]  # the farthest of 4 candidates against the closest


def test_verifier_pick_on_a_checkpoint_whose_verifier_is_the_oracle_is_refused(tiny_base_dirs, tmp_path):
    from lerobot_rl2.scripts.scaling_law import ScalingLawConfig, run

    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), push_to_hub=False)
    cfg.steering.hidden_dim, cfg.steering.num_critics = 16, 2
    cfg.verifier.type = "oracle"
    RL2Policy(cfg).save_pretrained(tmp_path / "ckpt")
    with pytest.raises(SystemExit, match=r"has --policy.verifier.type=oracle; give a checkpoint with its own verifier"):
        run(ScalingLawConfig(policy_path=str(tmp_path / "ckpt"), repo_id="local/none", verifier_pick=True))


def _result(errors: dict, samples: list[int]) -> ScalingLawResult:
    return ScalingLawResult(np.zeros(6), [0, 1, 2], [3, 4, 5], {}, {}, samples, "spy", None, errors)


def test_paired_picks_count_on_which_tuples_each_side_is_closer():
    same = {"failure": [[0.5, 0.5, 0.5], [0.3, 0.3, 0.3]], "success": [[0.1, 0.1, 0.1], [0.1, 0.1, 0.1]]}
    errors = {
        "oracle": {"rephrase": same, "rl2": {"failure": [[0.5] * 3, [0.2, 0.3, 0.1]], "success": same["success"]}},
        "verifier": {"rephrase": same, "rl2": same},
    }
    rows = {(r["set"], r["a"], r["b"]): r for r in paired_picks(_result(errors, [1, 4]), 4)}
    r = rows[("failure", "rl2, oracle", "rephrase, oracle")]
    assert (r["a_closer"], r["b_closer"], r["p"]) == (2, 0, 0.5)  # the tie is neither's; exact two-sided 2 : 0
    assert r["mean_a"] == pytest.approx(0.2) and r["mean_b"] == pytest.approx(0.3)
    r = rows[("failure", "rephrase, verifier at N = 4", "rephrase, N = 1")]
    assert (r["a_closer"], r["b_closer"]) == (3, 0)
    assert (rows[("success", "rl2, verifier", "rephrase, verifier")]["a_closer"], len(rows)) == (0, 8)
    with pytest.raises(ValueError, match=r"N = 8 is not among the study's sample counts \[1, 4\]"):
        paired_picks(_result(errors, [1, 4]), 8)


def test_a_study_written_again_from_its_json_gives_the_same_tables(study, tmp_path):
    from lerobot_rl2.scripts.scaling_law import ScalingLawConfig, run, write_study

    policy, batch = study
    res = run_scaling_law(policy, batch, [1, 2], ["repeated", "rephrase"], 2, max_prompts=2, verifier=OracleVerifier())
    write_study(res, ScalingLawConfig(output_dir=str(tmp_path / "a"), paired_at=2))
    written = (tmp_path / "a" / "scaling_law.json").read_text()
    assert "### Paired by tuple at N = 2" in (tmp_path / "a" / "scaling_law.md").read_text()
    run(ScalingLawConfig(from_json=str(tmp_path / "a" / "scaling_law.json"), output_dir=str(tmp_path / "a")))
    assert (tmp_path / "a" / "scaling_law.json").read_text() == written  # the JSON is the record, left as it was
    run(ScalingLawConfig(from_json=str(tmp_path / "a" / "scaling_law.json"), output_dir=str(tmp_path / "b")))
    assert (tmp_path / "b" / "scaling_law.md").read_text() == (tmp_path / "a" / "scaling_law.md").read_text()


@pytest.mark.parametrize("study_json", sorted(REPO.glob("docs/results/**/scaling_law.json")), ids=str)
def test_each_published_study_is_its_json_tables(study_json, tmp_path):
    from lerobot_rl2.scripts.scaling_law import ScalingLawConfig, run

    run(ScalingLawConfig(from_json=str(study_json), output_dir=str(tmp_path)))
    assert (tmp_path / "scaling_law.md").read_text() == (study_json.parent / "scaling_law.md").read_text()

"""Verifiers: the critic ranks by return on a toy MDP; the contrastive verifier learns from sim demos and ships
in the checkpoint; lerobot-eval runs with each verifier type."""

from __future__ import annotations

import json
import threading
from http.server import ThreadingHTTPServer

import pytest
import torch
from eval_helpers import run_script

from lerobot_rl2.configs import bundled
from lerobot_rl2.configuration_rl2 import SteeringConfig
from lerobot_rl2.heads.networks import SteeringBatch
from lerobot_rl2.heads.qam import SteeringHead
from lerobot_rl2.heads.verifiers import CriticVerifier, VerifierInput


def test_critic_verifier_scores_correlate_with_return_on_a_toy_mdp():
    """One-step MDP: in state s (one-hot of 4) action a in R^2 pays −‖a − g_s‖². Trained on random actions, the
    critic verifier must rank fresh candidates like the true return (Spearman > 0.9 in every state)."""
    from scipy.stats import spearmanr

    torch.manual_seed(0)
    goals = torch.tensor([[0.5, -0.5], [-0.5, 0.5], [0.0, 0.8], [-0.8, 0.0]])
    cfg = SteeringConfig(horizon=1, action_dims=2, hidden_dim=64, num_layers=2, num_critics=4, target_tau=0.05,
                         inv_temperature=0.0, flow_steps=4)  # fmt: skip
    head = SteeringHead(cfg, obs_dim=4)
    opt = torch.optim.Adam(head.critic.parameters(), lr=3e-3)
    for _ in range(1500):
        s = torch.randint(0, 4, (256,))
        a = torch.rand(256, 2) * 2 - 1
        r = -((a - goals[s]) ** 2).sum(-1)
        loss, _ = head.critic_loss(SteeringBatch(obs=torch.eye(4)[s], actions=a, chunk_reward=r,
                                                 next_obs=torch.eye(4)[s], next_mask=torch.zeros(256)))  # fmt: skip
        opt.zero_grad()
        loss.backward()
        opt.step()
        head.update_targets()
    verifier = CriticVerifier(head, horizon=1, action_dims=2)
    cands = torch.rand(4, 2, 10, 1, 2) * 2 - 1  # (B = states, P, S, chunk, A)
    scores = verifier.score(VerifierInput(observation={}, prompts=[["x", "y"]] * 4, actions=cands, actions_norm=cands,
                                          latents=torch.eye(4).unsqueeze(1).expand(4, 2, 4)))  # fmt: skip
    true_return = -((cands[:, :, :, 0] - goals.view(4, 1, 1, 2)) ** 2).sum(-1)
    for b in range(4):
        rho = spearmanr(scores[b].flatten().numpy(), true_return[b].flatten().numpy()).statistic
        assert rho > 0.9, (b, rho)


def test_ranking_loss_learns_which_candidates_are_close_to_the_demo_chunk():
    """Known answer: the demo chunk moves +x in red scenes and −x in blue ones; candidates are that chunk scaled
    and noised. Trained with the ranking loss alone, the contrastive model must order fresh candidates by their
    distance to the (unseen) demo chunk: Spearman > 0.8 and a pick far closer than chance (regret < 0.3)."""
    from lerobot_rl2.configuration_rl2 import VerifierConfig
    from lerobot_rl2.heads.contrastive import (
        ContrastiveVerifierModel,
        VerifierExamples,
        candidate_ranking,
        chunk_distances,
    )

    def examples(n: int, k: int, g: torch.Generator) -> VerifierExamples:
        red = torch.rand(n, generator=g) < 0.5
        images = torch.zeros(n, 3, 16, 16)
        images[red, 0], images[~red, 2] = 1.0, 1.0
        sign = torch.where(red, 1.0, -1.0).view(n, 1, 1)
        demo = torch.zeros(n, 4, 2)
        demo[..., 0] = sign[..., 0] * torch.linspace(0.25, 1.0, 4)
        scale = torch.rand(n, k, 1, 1, generator=g) * 3 - 1.5  # −1.5 … 1.5 x the demo: some go the wrong way
        cands = demo.unsqueeze(1) * scale + 0.1 * torch.randn(n, k, 4, 2, generator=g)
        return VerifierExamples(images=(images * 255).to(torch.uint8), instructions=["put it away"] * n,
                                history=torch.zeros(n, 0, 2), history_len=torch.zeros(n, dtype=torch.long),
                                chunks=demo, episode=torch.arange(n).numpy(), candidates=cands,
                                distances=chunk_distances(cands, demo, torch.ones(2), 4))  # fmt: skip

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = VerifierConfig(type="contrastive", contrastive_dim=32, contrastive_image_size=16, contrastive_history=0)
    model = ContrastiveVerifierModel(cfg, action_dim=2)
    before = candidate_ranking(model, examples(128, 8, g))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(300):
        ex = examples(32, 8, g)
        loss = model.ranking_loss(ex.images.float() / 255, ex.instructions, ex.history, ex.history_len,
                                  ex.candidates, ex.distances)  # fmt: skip
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = candidate_ranking(model, examples(128, 8, g))
    assert abs(before["rank_spearman"]) < 0.3, before
    assert after["rank_spearman"] > 0.8 and after["rank_pick_regret"] < 0.3, after


@pytest.fixture(scope="module")
def trained_contrastive(tiny_base_dirs, tmp_path_factory):
    """rl2-make-demos (3 tasks, PNG frames) -> rl2-train-verifier into an rl2 checkpoint over the tiny pi0, with
    the base's own candidates (2 prompts x 2 samples) ranked at 24 training frames and tested at 16 held-out ones."""
    work = tmp_path_factory.mktemp("verifier")
    run_script("make_demos", f"--root={work / 'demos'}", "--tasks=[cube_in_toolbox,carrot_on_plate,cube_on_towel]",
               "--episodes_per_task=6", "--image_size=32", "--use_videos=false")  # fmt: skip
    reph = bundled("rephrases_piperx.yaml")
    run_script("train_verifier", f"--dataset_root={work / 'demos'}", f"--policy.path={tiny_base_dirs['pi0']}",
               "--policy.steering.hidden_dim=16", "--policy.steering.num_critics=2", f"--rephrases_path={reph}",
               f"--policy.rephrases_path={reph}", *CANDIDATES, "--steps=300", "--verifier.contrastive_image_size=32",
               f"--output_dir={work / 'out'}")  # fmt: skip
    return work / "out"


CANDIDATES = ["--policy.sampling.num_prompts=2", "--policy.sampling.samples_per_prompt=2", "--candidate_frames=24",
              "--ranking_val_frames=16"]  # fmt: skip


def test_contrastive_verifier_ranks_the_true_chunk_on_held_out_demos(trained_contrastive):
    report = json.loads((trained_contrastive / "verifier_report.json").read_text())
    # true chunk vs 4 noisy copies + 3 chunks of other tasks, on held-out episodes: chance is 1/8
    assert report["top1_all"] >= 3 * report["chance_all"], report
    assert report["top1_perturbed"] > report["chance_perturbed"] + 0.2, report
    assert report["top1_wrong_task"] > report["chance_wrong_task"] + 0.2, report
    assert (trained_contrastive / "plots" / "verifier_loss.png").is_file()
    # the base's own candidates: P x S = 4 per frame, ranked at the training frames, tested at the held-out ones
    assert report["n_ranked"] == 24 and report["rank_n"] == 16 and report["rank_candidates"] == 4, report
    assert -1 <= report["rank_spearman"] <= 1, report
    assert report["rank_oracle_distance"] <= report["rank_pick_distance"], report
    assert report["rank_oracle_distance"] < report["rank_random_distance"], report


def test_retraining_the_contrastive_verifier_gives_the_same_weights(trained_contrastive, tiny_base_dirs, tmp_path):
    from safetensors.torch import load_file

    reph = bundled("rephrases_piperx.yaml")
    for d in ("again", "twice"):
        run_script("train_verifier", f"--dataset_root={trained_contrastive.parent / 'demos'}",
                   f"--policy.path={tiny_base_dirs['pi0']}", "--policy.steering.hidden_dim=16",
                   "--policy.steering.num_critics=2", f"--rephrases_path={reph}", f"--policy.rephrases_path={reph}",
                   *CANDIDATES, "--steps=20",
                   "--verifier.contrastive_image_size=32", f"--output_dir={tmp_path / d}")  # fmt: skip
    a, b = (load_file(tmp_path / d / "pretrained_model" / "model.safetensors") for d in ("again", "twice"))
    keys = [k for k in a if k.startswith("contrastive.")]
    assert keys and all(torch.equal(a[k], b[k]) for k in keys)


def test_contrastive_verifier_round_trips_in_the_checkpoint(trained_contrastive, tiny_base_dirs):
    from safetensors.torch import load_file

    from lerobot_rl2 import RL2Config, RL2Policy

    ckpt = trained_contrastive / "pretrained_model"
    policy = RL2Policy.from_pretrained(ckpt)
    assert policy.config.verifier.type == "contrastive" and policy.rl2_state.contrastive_verifier
    saved = load_file(ckpt / "model.safetensors")
    for k, v in policy.contrastive.state_dict().items():
        assert torch.equal(saved[f"contrastive.{k}"], v)
    assert not torch.equal(policy.contrastive.action_std, torch.ones_like(policy.contrastive.action_std))
    # asking for a contrastive verifier that was never trained is a load-time error that says what to run
    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), push_to_hub=False)
    cfg.verifier.type = "contrastive"
    with pytest.raises(ValueError, match="rl2-train-verifier"):
        RL2Policy(cfg)


@pytest.fixture
def remote_server():
    from verifier_server import _Handler

    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    _Handler.behaviour, _Handler.requests = "ok", []
    yield f"http://127.0.0.1:{srv.server_address[1]}", _Handler
    srv.shutdown()
    srv.server_close()


@pytest.mark.parametrize("verifier", ["critic", "random", "contrastive", "remote", "remote_down_fallback"])
def test_lerobot_eval_runs_with_each_verifier(verifier, trained_contrastive, remote_server, tmp_path):
    from eval_helpers import lerobot_eval

    url, handler = remote_server
    args = {"critic": ["--policy.verifier.type=critic"], "random": ["--policy.verifier.type=random"],
            "contrastive": [], "remote": ["--policy.verifier.type=remote", f"--policy.verifier.remote_url={url}"],
            "remote_down_fallback": ["--policy.verifier.type=remote", "--policy.verifier.remote_url=http://127.0.0.1:9",
                                     "--policy.verifier.fallback=critic", "--policy.verifier.remote_retries=0",
                                     "--policy.verifier.remote_timeout_s=0.5"]}[verifier]  # fmt: skip
    tel = tmp_path / "tel"
    info = lerobot_eval(trained_contrastive / "pretrained_model", tmp_path / "eval", "--policy.mode=repeated",
                        "--policy.sampling.num_prompts=2", "--policy.sampling.samples_per_prompt=2",
                        f"--policy.telemetry_dir={tel}", *args, episode_length=12)  # fmt: skip
    assert info["overall"]["n_episodes"] == 2
    lines = [json.loads(x) for x in (tel / "telemetry.jsonl").read_text().splitlines()]
    assert len(lines) == 4 and all(0 <= x["sample_index"] < 4 for x in lines)
    if verifier == "remote":
        assert len(handler.requests) == 4  # one request (all candidates) per replanning step and env


def test_oracle_verifier_under_lerobot_eval_is_a_clear_error(trained_contrastive, tmp_path):
    from eval_helpers import lerobot_eval

    with pytest.raises(Exception, match="ground"):
        lerobot_eval(trained_contrastive / "pretrained_model", tmp_path / "eval", "--policy.mode=repeated",
                     "--policy.verifier.type=oracle", "--policy.sampling.num_prompts=2", episode_length=4)  # fmt: skip


def test_contrastive_verifier_scores_every_candidate_against_the_current_instruction():
    """CoVer's selection embeds one reference text per observation: the same chunk scores the same in every prompt
    group, whatever that group's rephrase, and the rephrases do not change any score."""
    from lerobot_rl2.configuration_rl2 import VerifierConfig
    from lerobot_rl2.heads.contrastive import ContrastiveVerifierModel
    from lerobot_rl2.heads.verifiers import ContrastiveVerifier, VerifierInput

    torch.manual_seed(0)
    cfg = VerifierConfig(type="contrastive", contrastive_dim=16, contrastive_image_size=16, contrastive_history=2,
                         chunk=4)  # fmt: skip
    model = ContrastiveVerifierModel(cfg, action_dim=3).eval()
    verifier = ContrastiveVerifier(model, "observation.images.front")
    b, p, s = 2, 3, 2
    actions = torch.randn(b, p, s, 4, 3)
    actions[:, 2, 1] = actions[:, 0, 0]  # one chunk in two prompt groups
    obs = {"observation.images.front": torch.rand(b, 3, 16, 16)}
    history = torch.randn(b, 2, 3)

    def scores(prompts: list[list[str]]) -> torch.Tensor:
        inp = VerifierInput(observation=obs, prompts=prompts, actions=actions, actions_norm=actions,
                            latents=torch.zeros(b, p, 1), history=history)  # fmt: skip
        return verifier.score(inp)

    got = scores([["put the cube in the box", "cube into box", "red thing in the bin"], ["carrot on plate"] * 3])
    assert got.shape == (b, p, s)
    torch.testing.assert_close(got[:, 2, 1], got[:, 0, 0])
    torch.testing.assert_close(scores([["put the cube in the box", "x", "y"], ["carrot on plate", "z", "w"]]), got)
    # the known answer: cos(image + current instruction, history + chunk)
    ref = model.embed_observation(obs["observation.images.front"], ["put the cube in the box", "carrot on plate"])
    act = model.embed_actions(history.repeat_interleave(p * s, 0), actions.reshape(b * p * s, 4, 3))
    torch.testing.assert_close(got, (ref.reshape(b, 1, 1, -1) * act.reshape(b, p, s, -1)).sum(-1))
    # and another current instruction does change them
    assert not torch.allclose(scores([["carrot on plate"] * 3, ["carrot on plate"] * 3])[0], got[0])

"""Algorithm 1: exact identities of compositional steering and adaptive gating, every mode, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_batch, placeholder_state

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
from lerobot_rl2.bases.latents import aggregate_latents
from lerobot_rl2.configs import bundled
from lerobot_rl2.configuration_rl2 import MODES, DetectorConfig, RL2ConfigError
from lerobot_rl2.data.rephrases import RephraseError, load_rephrases
from lerobot_rl2.heads.novelty import NoveltyError, NoveltyTest
from lerobot_rl2.inference.flow import composed_velocity
from lerobot_rl2.inference.planner import gripper_vote, select

REPO = Path(__file__).resolve().parents[3]
TASK = "pick up the red cube and put it in the toolbox"
OTHER = "put the carrot on the plate"
REPHRASES = {
    TASK: [
        "grab the red block and drop it into the toolbox",
        "move the red cube to the toolbox",
        "put the red cube inside the tool box",
    ],
    OTHER: ["place the carrot onto the plate", "move the carrot to the plate", "the carrot goes on the plate"],
}


@pytest.fixture(scope="module")
def rephrases_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("reph") / "rephrases.json"
    f.write_text(json.dumps(REPHRASES))
    return str(f)


def _policy(base_dir, mode, rephrases=None, **sampling):
    cfg = RL2Config(base_policy_path=str(base_dir), mode=mode, rephrases_path=rephrases, push_to_hub=False)
    cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
    cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = sampling.get("p", 3), sampling.get("s", 2)
    # compose_adaptive: a placeholder band, replaced by set_detector_band(...) below
    return RL2Policy(cfg, rl2_state=placeholder_state() if mode == "compose_adaptive" else None)


def _rollout(policy, steps=3, seed=0):
    pre, post = make_rl2_pre_post_processors(policy.config)
    policy.reset()
    torch.manual_seed(seed)
    outs = []
    for t in range(steps):
        batch = pre(make_batch(2, task=TASK, seed=t))
        with torch.inference_mode():
            outs.append(post(policy.predict_action_chunk(batch)))
    return torch.stack(outs)


@pytest.fixture(scope="module")
def pi0(tiny_base_dirs):
    return tiny_base_dirs["pi0"]


def test_w1_composition_equals_plain_sampling_and_w0_equals_the_head(pi0, rephrases_file):
    policy = _policy(pi0, "compose_always", rephrases_file)
    sampler, head = policy._extractor.sampler, policy.steering
    adapter = sampler.adapter
    ctx = sampler.encode(make_batch(2, task=TASK), [[TASK], [TASK]])
    probe = adapter.sample(ctx, noise=torch.randn(2, 10, adapter.max_action_dim))
    e = aggregate_latents(probe.latents, policy.config.latent)
    ctx = adapter.expand(ctx, 3)
    e_rows = e.repeat_interleave(3, 0)
    noise = torch.randn(6, 10, adapter.max_action_dim)
    plain = adapter.sample(ctx, noise=noise, return_latents=False).actions
    w1 = adapter.sample(ctx, noise=noise, velocity_fn=composed_velocity(head, e_rows, torch.ones(6), 4, 7)).actions
    assert torch.equal(w1, plain)  # exact: w = 1 is the base's own sampler
    w0 = adapter.sample(ctx, noise=noise, velocity_fn=composed_velocity(head, e_rows, torch.zeros(6), 4, 7)).actions
    alone = head.sample(e_rows, noise=noise[:, :4, :7].reshape(6, -1)).reshape(6, 4, 7)
    torch.testing.assert_close(w0[:, :4, :7], alone, atol=1e-5, rtol=0)  # w = 0 is the steering head alone
    assert not torch.allclose(w0[:, :4, :7], plain[:, :4, :7])


@pytest.mark.parametrize(
    ("band", "reference", "fallback"),
    [
        (float("inf"), "rephrase", "rephrase"),
        (float("-inf"), "compose_always", "rephrase"),
        (float("-inf"), "compose_always", "vanilla"),
    ],
)
def test_adaptive_with_infinite_bands_equals_its_two_branches(pi0, rephrases_file, band, reference, fallback):
    ref = _policy(pi0, reference, rephrases_file)
    ada = _policy(pi0, "compose_adaptive", rephrases_file)
    ada.config.sampling.adaptive_fallback = fallback
    ada.load_state_dict(ref.state_dict(), strict=False)
    ada.set_detector_band(np.full(5, band))
    a, b = _rollout(ref), _rollout(ada)
    assert torch.equal(a, b)
    assert {br for t in ada.telemetry for br in t.branch} == {"rephrase" if band > 0 else "compose"}


def test_adaptive_vanilla_fallback_is_the_base_alone_where_nothing_is_flagged(pi0, rephrases_file):
    """``adaptive_fallback=vanilla``, band +∞: every chunk is ``vanilla``'s — LeRobot's own sampler on the current
    instruction, with the noise it draws itself from the same seed — at every step, not just the first."""
    ada = _policy(pi0, "compose_adaptive", rephrases_file)
    ada.config.sampling.adaptive_fallback = "vanilla"
    ada.set_detector_band(np.full(5, float("inf")))
    got, van = _rollout(ada, steps=4), _rollout(_policy(pi0, "vanilla"), steps=4)
    torch.testing.assert_close(got, van, atol=1e-5, rtol=0)
    assert not torch.allclose(van[0], van[1], atol=1e-3)  # each step has noise of its own
    assert {br for t in ada.telemetry for br in t.branch} == {"vanilla"}
    assert all(t.prompt == [TASK, TASK] for t in ada.telemetry)


def _novelty(policy, novel: bool) -> NoveltyTest:
    """A test whose every latent is novel (a reference far away, calibration scores 0: p = 1/5) or none is (infinite
    calibration scores: p = 1)."""
    d = policy.detector.lstm.input_size
    return NoveltyTest(center=np.zeros(d), scale=np.ones(d), reference=np.full((4, d), 1e6),
                       calibration=np.full(4, 0.0 if novel else np.inf), k=1)  # fmt: skip


def test_a_novel_first_step_steers_the_whole_episode_and_is_tested_once(pi0, rephrases_file):
    """Band +∞ (SAFE never flags): with a first step the novelty test flags, every step is ``compose_always``'s; the
    test runs once per episode, at its first step. Nothing novel: the base alone, as without the test."""
    always = _policy(pi0, "compose_always", rephrases_file)
    ada = _policy(pi0, "compose_adaptive", rephrases_file)
    ada.config.sampling.adaptive_fallback = "vanilla"
    ada.config.detector.novelty_alpha = 0.25
    ada.load_state_dict(always.state_dict(), strict=False)
    test, calls = _novelty(ada, novel=True), []
    flags = test.flags
    test.flags = lambda x, a: (calls.append(len(x)), flags(x, a))[1]
    ada.set_detector_bands({"*": {0.1: np.full(5, np.inf)}}, novelty=test)
    assert torch.equal(_rollout(ada, steps=3), _rollout(always, steps=3))
    assert {br for t in ada.telemetry for br in t.branch} == {"compose"} and calls == [2]
    ada.set_detector_bands({"*": {0.1: np.full(5, np.inf)}}, novelty=_novelty(ada, novel=False))
    torch.testing.assert_close(_rollout(ada, steps=3), _rollout(_policy(pi0, "vanilla"), steps=3), atol=1e-5, rtol=0)
    assert {br for t in ada.telemetry for br in t.branch} == {"vanilla"}


def test_novelty_alpha_needs_a_test_that_can_flag_at_it(pi0, rephrases_file):
    cfg = RL2Config(base_policy_path=str(pi0), mode="compose_adaptive", rephrases_path=rephrases_file,
                    push_to_hub=False)  # fmt: skip
    cfg.detector.novelty_alpha = 0.1
    with pytest.raises(ValueError, match=r"needs a novelty test in the checkpoint.*--novelty_rollouts"):
        RL2Policy(cfg, rl2_state=placeholder_state())
    ada = _policy(pi0, "compose_adaptive", rephrases_file)
    ada.config.detector.novelty_alpha = 0.1  # below 1/5, the smallest p-value of a test calibrated on 4 rollouts
    with pytest.raises(NoveltyError, match=r"novelty_alpha=0\.1 can never flag"):
        ada.set_detector_bands({"*": {0.1: np.full(5, np.inf)}}, novelty=_novelty(ada, novel=True))
    with pytest.raises(RL2ConfigError, match=r"--policy.detector.novelty_alpha must be in \(0, 1\), got 1.5"):
        DetectorConfig(novelty_alpha=1.5)


@pytest.mark.parametrize("mode", [m for m in MODES if m != "vanilla"])
def test_every_mode_advances_the_global_rng_as_vanilla_does(pi0, rephrases_file, mode):
    """Candidate 0 of each observation takes the global RNG, everything else a generator of the step's own: after
    the same steps the global RNG is where ``vanilla`` leaves it, so unflagged episodes stay vanilla's episodes."""
    policy = _policy(pi0, mode, rephrases_file)
    if mode == "compose_adaptive":
        policy.set_detector_band(np.full(5, 0.5))
    _rollout(_policy(pi0, "vanilla"), steps=3)
    after_vanilla = torch.random.get_rng_state()
    out = _rollout(policy, steps=3)
    assert torch.equal(torch.random.get_rng_state(), after_vanilla)
    if mode == "compose_always":  # the step's generator is seeded anew each step: fresh weights
        w0, w1 = (t.extra["weights"][0] for t in policy.telemetry[:2])
        assert not torch.equal(w0, w1)
    assert not torch.allclose(out[0], out[1], atol=1e-3)


def test_adaptive_vanilla_fallback_mixes_the_branches_per_observation(pi0, rephrases_file):
    """One flagged and one unflagged observation in a batch: the flagged one gets compose_always's choice, the
    other the base's own sample, both with the noise they would have had alone."""
    batch_tasks = [TASK, OTHER]

    def step0(policy):
        pre, post = make_rl2_pre_post_processors(policy.config)
        policy.reset()
        torch.manual_seed(0)
        batch = make_batch(2, task=TASK)
        batch["task"] = batch_tasks
        with torch.inference_mode():
            return post(policy.predict_action_chunk(pre(batch)))

    always = _policy(pi0, "compose_always", rephrases_file)
    ada = _policy(pi0, "compose_adaptive", rephrases_file)
    ada.config.sampling.adaptive_fallback = "vanilla"
    ada.load_state_dict(always.state_dict(), strict=False)
    ada.set_detector_bands({TASK: {0.1: np.full(5, np.inf)}, OTHER: {0.1: np.full(5, -np.inf)},
                            "*": {0.1: np.full(5, np.inf)}})  # fmt: skip
    got, ref = step0(ada), step0(always)
    assert ada.telemetry[0].branch == ["vanilla", "compose"]
    assert [len(w) for w in ada.telemetry[0].extra["weights"]] == [1, ada.config.sampling.num_prompts * 2]
    assert torch.equal(got[1], ref[1])
    assert not torch.allclose(got[0], ref[0])
    van = _policy(pi0, "vanilla")
    pre, post = make_rl2_pre_post_processors(van.config)
    torch.manual_seed(0)  # vanilla draws its own noise: the unflagged observation got the same
    with torch.inference_mode():
        alone = post(van.predict_action_chunk(pre(make_batch(2, task=TASK))))
    torch.testing.assert_close(got[0], alone[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("mode", MODES)
def test_every_mode_produces_a_chunk(pi0, rephrases_file, mode):
    policy = _policy(pi0, mode, rephrases_file)
    if mode == "compose_adaptive":
        policy.set_detector_band(np.full(5, 0.5))
    out = _rollout(policy, steps=2)
    assert out.shape == (2, 2, 10, 7) and torch.isfinite(out).all()
    if mode != "vanilla":
        assert len(policy.telemetry) == 2 and len(policy.telemetry[0].prompt) == 2


def test_winning_rephrase_carries_to_the_next_step(pi0, rephrases_file):
    policy = _policy(pi0, "rephrase", rephrases_file)
    _rollout(policy, steps=2)
    t0, t1 = policy.telemetry
    for i in range(2):
        assert t1.extra["prompts"][i][0] == t0.prompt[i]  # the step-0 winner is the step-1 instruction
        assert sorted(t1.extra["prompts"][i]) != [] and len(set(t1.extra["prompts"][i])) == 3
        assert policy._current_prompts[i] == t1.prompt[i]


def test_selection_rules():
    scores = torch.tensor([[[0.0, 10.0], [4.0, 5.0]]])  # prompt 0: mean 5, max 10; prompt 1: mean 4.5
    assert [int(v) for v in select(scores, "hierarchical")] == [0, 1]
    scores = torch.tensor([[[0.0, 6.0], [5.5, 5.5]]])
    assert [int(v) for v in select(scores, "hierarchical")] == [1, 0]
    assert [int(v) for v in select(scores, "argmax")] == [0, 1]


def test_gripper_majority_vote():
    group = torch.zeros(1, 3, 2, 2)
    group[0, :, :, 1] = torch.tensor([[1.0, -1.0], [0.8, -1.0], [-1.0, 1.0]])  # step 0: 2 of 3 closed
    chosen = group[0, 2].unsqueeze(0)  # the chosen sample is open at step 0
    voted = gripper_vote(group, chosen, dim=1, threshold=0.0)
    assert voted[0, 0, 1] == pytest.approx(0.8) and voted[0, 1, 1] == -1.0  # closed side's (lower) median


def test_heads_trained_for_another_latent_fail_at_load_with_what_to_do(pi0, tmp_path):
    policy = _policy(pi0, "vanilla")
    policy.save_pretrained(tmp_path / "rl2")
    with pytest.raises(ValueError, match="do not fit this configuration") as e:
        RL2Policy.from_pretrained(tmp_path / "rl2", config=RL2Config(
            base_policy_path=str(pi0), latent=type(policy.config.latent)(token_agg="concat:2"), push_to_hub=False,
            steering=policy.config.steering))  # fmt: skip
    assert "--policy.latent" in str(e.value)


@pytest.fixture(scope="module")
def rl2_checkpoint(pi0, tmp_path_factory):
    """A small rl2 checkpoint over the tiny pi0 with a finite combined band (adaptive steering can fire)."""
    from eval_helpers import save_rl2

    cfg = RL2Config(base_policy_path=str(pi0), push_to_hub=False)
    cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
    policy = RL2Policy(cfg)
    policy.set_detector_band(np.full(4, 0.5))
    return save_rl2(policy, tmp_path_factory.mktemp("rl2_ckpt"))


@pytest.mark.parametrize("mode", MODES)
def test_lerobot_eval_runs_every_mode_and_writes_telemetry(mode, rl2_checkpoint, tmp_path):
    """lerobot-eval --policy.path=<rl2 dir> --env.type=piperx --policy.mode=<m>, offline, with the shipped
    rephrases; non-vanilla modes write telemetry (one line per replanning step and env) and an episode plot."""
    import gc

    from eval_helpers import lerobot_eval

    tel = tmp_path / "telemetry"
    reph = bundled("rephrases_piperx.yaml")
    info = lerobot_eval(rl2_checkpoint, tmp_path / "eval", f"--policy.mode={mode}", f"--policy.rephrases_path={reph}",
                        "--policy.sampling.num_prompts=3", "--policy.sampling.samples_per_prompt=2",
                        f"--policy.telemetry_dir={tel}", task="cube_in_toolbox", episode_length=12)  # fmt: skip
    assert info["overall"]["n_episodes"] == 2
    gc.collect()  # the policy is gone: its telemetry writer plotted the last batch
    if mode == "vanilla":
        assert not tel.exists()
        return
    lines = [json.loads(x) for x in (tel / "telemetry.jsonl").read_text().splitlines()]
    assert len(lines) == 2 * 2  # 12 steps / 10 per chunk -> 2 replanning steps, 2 envs
    assert {x["env"] for x in lines} == {0, 1} and (tel / "episode_batch_0.png").is_file()
    if mode in ("rephrase", "rbf", "compose_always", "compose_adaptive"):
        instruction = "put the red cube in the toolbox"
        rephrases = set(load_rephrases(bundled("rephrases_piperx.yaml"))[instruction]) | {instruction}
        assert {x["prompt"] for x in lines} <= rephrases
    if mode == "compose_adaptive":
        assert all(x["band"] == 0.5 and x["detector_score"] is not None for x in lines)
        assert {x["branch"] for x in lines} <= {"compose", "vanilla"}  # the default fallback: the base alone
        assert all((x["branch"] == "compose") == (x["detector_score"] >= 0.5) for x in lines)
    if mode == "compose_always":
        assert any(w < 1.0 for x in lines for w in x["weights"])


def test_shipped_rephrases_cover_every_bundled_task():
    from lerobot_rl2.data.rephrases import prompts_for
    from lerobot_rl2.sim.tasks import TASKS

    reph = load_rephrases(bundled("rephrases_piperx.yaml"))
    for t in TASKS.values():
        assert len(set(prompts_for(reph, t.instruction, t.instruction, 8))) == 8


def test_user_errors_fail_at_load_time(pi0, rephrases_file, tmp_path):
    cfg = RL2Config(base_policy_path=str(pi0), mode="compose_adaptive", rephrases_path=rephrases_file,
                    push_to_hub=False)  # fmt: skip
    with pytest.raises(ValueError, match="needs a trained detector"):
        RL2Policy(cfg)
    with pytest.raises(ValueError, match="rephrases_path"):
        RL2Policy(RL2Config(base_policy_path=str(pi0), mode="rephrase", push_to_hub=False))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(RephraseError, match="not valid JSON"):
        RL2Policy(RL2Config(base_policy_path=str(pi0), mode="rephrase", rephrases_path=str(bad), push_to_hub=False))
    policy = _policy(pi0, "rephrase", rephrases_file)
    pre, _ = make_rl2_pre_post_processors(policy.config)
    with pytest.raises(RephraseError, match="no rephrases for task 'stack the blocks'"):
        policy.predict_action_chunk(pre(make_batch(1, task="stack the blocks")))


@pytest.mark.parametrize("mode", ["vanilla", "rephrase", "compose_always", "compose_adaptive"])
def test_every_mode_reads_its_cameras_only_when_it_replans(pi0, rephrases_file, mode):
    """What lets Meta-World render every ``n_action_steps`` only (``LEROBOT_RL2_METAWORLD_RENDER_EVERY``): frames
    between replans may be anything, the actions are the same."""
    policy = _policy(pi0, mode, rephrases_file)
    pre, _ = make_rl2_pre_post_processors(policy.config)
    k = policy.config.n_action_steps
    assert k > 1

    def actions(noise_at: str) -> torch.Tensor:
        policy.reset()
        torch.manual_seed(0)
        out = []
        for t in range(2 * k + 1):
            batch = make_batch(2, task=TASK, seed=t)
            if (noise_at == "between" and t % k) or (noise_at == "replan" and t == k):
                g = torch.Generator().manual_seed(1000 + t)
                batch = {key: torch.rand(v.shape, generator=g) if key.startswith("observation.images") else v
                         for key, v in batch.items()}  # fmt: skip
            with torch.inference_mode():
                out.append(policy.select_action(pre(batch)))
        return torch.stack(out)

    true = actions("nowhere")
    assert torch.equal(actions("between"), true)
    assert not torch.equal(actions("replan"), true)  # where it replans, the frame counts

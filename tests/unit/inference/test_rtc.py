"""Real-time chunking: vanilla under RTC is the base's own RTC sampler bit for bit, the guidance is a no-op where the
prefix weights are zero and pulls every mode's chunk towards the leftover where they are not, and bad calls fail with
what to do."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import make_batch, placeholder_state
from lerobot.configs import RTCAttentionSchedule
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import supports_rtc_inference

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors

TASK = "pick up the red cube and put it in the toolbox"
REPHRASES = {TASK: ["grab the red block and drop it into the toolbox", "move the red cube to the toolbox"]}


@pytest.fixture(scope="module")
def rephrases_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("reph") / "rephrases.json"
    f.write_text(json.dumps(REPHRASES))
    return str(f)


def _policy(base_dir, mode, rephrases=None, rtc: RTCConfig | None = None):
    cfg = RL2Config(base_policy_path=str(base_dir), mode=mode, rephrases_path=rephrases, push_to_hub=False)
    cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
    cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = 3, 2
    policy = RL2Policy(cfg, rl2_state=placeholder_state() if mode == "compose_adaptive" else None)
    policy.config.rtc_config = rtc  # what lerobot-rollout --inference.type=rtc does, then init_rtc_processor()
    policy.init_rtc_processor()
    return policy


def _chunk(policy, seed: int = 3, **rtc_kwargs):
    pre, _ = make_rl2_pre_post_processors(policy.config)
    policy.reset()
    batch = pre(make_batch(2, task=TASK, seed=1))
    torch.manual_seed(seed)
    with torch.no_grad():
        return policy.predict_action_chunk(batch, **rtc_kwargs)


def _leftover(steps: int = 6, seed: int = 0) -> torch.Tensor:
    """An executing chunk's unsent actions (B=2, T, 7), robot units."""
    return 0.5 * torch.randn(2, steps, 7, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("kind", ["pi0", "pi05", "smolvla"])
def test_vanilla_under_rtc_is_the_bases_own_rtc_sampler(tiny_base_dirs, kind):
    rtc = RTCConfig(execution_horizon=8, max_guidance_weight=5.0)
    policy = _policy(tiny_base_dirs[kind], "vanilla", rtc=rtc)
    assert policy.supports_rtc() and supports_rtc_inference(policy)  # what lerobot-rollout checks
    prev = _leftover()
    ours = _chunk(policy, inference_delay=2, prev_chunk_left_over=prev)
    base, vla = policy.base, policy.vla
    base.config.rtc_config = rtc
    base.init_rtc_processor()
    try:
        pre, _ = make_rl2_pre_post_processors(policy.config)
        base.reset()
        batch = vla.pre(dict(pre(make_batch(2, task=TASK, seed=1))))
        torch.manual_seed(3)
        with torch.no_grad():
            chunk = base.predict_action_chunk(
                batch, inference_delay=2, prev_chunk_left_over=vla.normalize_actions(prev)
            )
        theirs = vla.post(chunk)
        base.config.rtc_config = None
        base.init_rtc_processor()
        torch.manual_seed(3)
        unguided = vla.post(base.predict_action_chunk(batch))
    finally:
        base.config.rtc_config = None
        base.init_rtc_processor()
    assert torch.equal(ours, theirs)
    assert not torch.allclose(ours, unguided)  # the guidance did act


@pytest.mark.parametrize("mode", ["compose_always", "rephrase"])
def test_rtc_with_zero_prefix_weights_changes_nothing(tiny_base_dirs, rephrases_file, mode):
    """ZEROS schedule and no delay: every prefix weight is 0, so each guided velocity equals the unguided one."""
    plain = _chunk(_policy(tiny_base_dirs["pi0"], mode, rephrases_file))
    rtc = RTCConfig(prefix_attention_schedule=RTCAttentionSchedule.ZEROS)
    policy = _policy(tiny_base_dirs["pi0"], mode, rephrases_file, rtc=rtc)
    assert torch.equal(_chunk(policy, inference_delay=0, prev_chunk_left_over=_leftover()), plain)


@pytest.mark.parametrize("mode", ["vanilla", "compose_always", "rephrase", "compose_adaptive"])
def test_rtc_pulls_the_chosen_chunk_towards_the_leftover(tiny_base_dirs, rephrases_file, mode):
    """The first ``inference_delay`` actions are executed while the chunk is planned: guidance brings them to the
    leftover's, in every mode (the composed velocity is guided too)."""
    delay, prev = 4, _leftover(steps=8, seed=5)
    policy = _policy(tiny_base_dirs["pi0"], mode, rephrases_file, rtc=RTCConfig(execution_horizon=8))
    if mode == "compose_adaptive":
        policy.set_detector_band(torch.full((5,), -float("inf")).numpy())  # every step flagged: composed
    guided = _chunk(policy, inference_delay=delay, prev_chunk_left_over=prev)
    plain = _chunk(policy)
    gap_guided = (guided[:, :delay] - prev[:, :delay]).abs().mean()
    gap_plain = (plain[:, :delay] - prev[:, :delay]).abs().mean()
    assert gap_guided < 0.25 * gap_plain


def test_rtc_calls_that_cannot_work_fail_with_what_to_do(tiny_base_dirs):
    unset = _policy(tiny_base_dirs["pi0"], "vanilla")
    with pytest.raises(ValueError, match=r"real-time chunking is not set up: set policy.config.rtc_config"):
        _chunk(unset, inference_delay=1, prev_chunk_left_over=_leftover())
    policy = _policy(tiny_base_dirs["pi0"], "vanilla", rtc=RTCConfig())
    with pytest.raises(ValueError, match=r"prev_chunk_left_over has shape \(2, 6, 5\); RTC needs .* \(T, 7\)"):
        _chunk(policy, inference_delay=1, prev_chunk_left_over=_leftover()[..., :5])
    pre, _ = make_rl2_pre_post_processors(policy.config)
    with torch.inference_mode(), pytest.raises(RuntimeError, match=r"cannot run under torch.inference_mode\(\)"):
        policy.predict_action_chunk(pre(make_batch(2, task=TASK)), inference_delay=1, prev_chunk_left_over=_leftover())
    off = _policy(tiny_base_dirs["pi0"], "vanilla", rtc=RTCConfig(enabled=False))  # disabled: the leftover is unused
    assert torch.equal(_chunk(off, inference_delay=2, prev_chunk_left_over=_leftover()), _chunk(off))

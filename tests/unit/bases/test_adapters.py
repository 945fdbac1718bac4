"""Adapters: shared-prefix sampling == naive sampling, latents == action_out_proj inputs, time convention."""

from __future__ import annotations

import pytest
import torch
from conftest import make_batch

from lerobot_rl2.bases.flow import CandidateSampler, make_adapter
from lerobot_rl2.bases.latents import aggregate_latents, latent_dim
from lerobot_rl2.bases.loading import load_base_policy, load_base_processors
from lerobot_rl2.configuration_rl2 import LatentConfig

KINDS = ["pi0", "pi05", "smolvla"]
PROMPTS = ["pick up the red cube", "grab the red block and drop it in the toolbox", "lift the cube"]


@pytest.fixture(scope="module")
def bases(tiny_base_dirs):
    out = {}
    for kind in KINDS:
        policy, d = load_base_policy(tiny_base_dirs[kind])
        out[kind] = (policy, *load_base_processors(d))
    return out


def _naive(policy, pre, batch, prompts, s, noise):
    """Every candidate as its own row through LeRobot's own sampler, recording action_out_proj inputs."""
    p = len(prompts[0])
    rows = {k: v.repeat_interleave(p * s, 0) for k, v in batch.items() if k != "task"}
    rows["task"] = [pr for ps in prompts for pr in ps for _ in range(s)]
    captured = []
    h = policy.model.action_out_proj.register_forward_hook(lambda m, i, o: captured.append(i[0].clone()))
    try:
        with torch.no_grad():
            actions = policy.predict_action_chunk(pre(rows), noise=noise)
    finally:
        h.remove()
    return actions, torch.stack(captured)


@pytest.mark.parametrize("kind", KINDS)
def test_shared_prefix_equals_naive_and_latents_are_action_out_proj_inputs(kind, bases):
    policy, pre, post = bases[kind]
    sampler = CandidateSampler(policy, pre, post)
    b, s = 2, 4
    prompts = [PROMPTS] * b
    batch = make_batch(b)
    cfg = policy.config
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(b * len(PROMPTS) * s, cfg.chunk_size, cfg.max_action_dim, generator=g)
    cands = sampler.sample(batch, prompts, s, noise=noise)
    naive, naive_latents = _naive(policy, pre, batch, prompts, s, noise)

    assert cands.actions_norm.shape == (b, len(PROMPTS), s, cfg.chunk_size, 7)
    assert (cands.actions_norm.reshape(naive.shape) - naive).abs().max() <= 1e-5
    steps = sampler.adapter.num_steps
    width = policy.model.action_out_proj.in_features
    assert cands.latents.shape == (steps, b, len(PROMPTS), s, cfg.chunk_size, width)
    assert (cands.latents.reshape(naive_latents.shape) - naive_latents).abs().max() <= 1e-5
    # unnormalized chunks are the base postprocessor applied to the normalized ones
    torch.testing.assert_close(cands.actions, post(cands.actions_norm))
    # different prompts really give different prefixes (the test is not vacuous)
    assert not torch.allclose(cands.actions_norm[:, 0], cands.actions_norm[:, 1])


@pytest.mark.parametrize("kind", KINDS)
def test_time_convention_and_identity_override(kind, bases):
    """u = dx/ds in RL² time is minus LeRobot's v at tau = 1 - s; an identity override changes nothing."""
    policy, pre, post = bases[kind]
    sampler = CandidateSampler(policy, pre, post)
    adapter = sampler.adapter
    batch = make_batch(1)
    ctx = adapter.expand(sampler.encode(batch, [PROMPTS[:2]]), 3)
    x = torch.randn(ctx.batch, adapter.chunk_size, adapter.max_action_dim, generator=torch.Generator().manual_seed(1))
    u, latent = adapter.velocity(ctx, x, 0.3)
    with torch.no_grad():
        v = adapter._denoise(ctx, x, torch.full((ctx.batch,), 0.7))
    torch.testing.assert_close(u, -v)
    assert latent.shape == (ctx.batch, adapter.chunk_size, adapter.latent_width)

    plain = adapter.sample(ctx, noise=x)
    seen = []

    def identity(x_, s_, ctx_, u_base, lat):
        seen.append(s_)
        return u_base

    overridden = adapter.sample(ctx, noise=x, velocity_fn=identity)
    assert torch.equal(plain.actions, overridden.actions)
    assert seen == pytest.approx([k / adapter.num_steps for k in range(adapter.num_steps)])
    # a constant field u = 0.5 integrates to x0 + 0.5 from s = 0 to 1: steps of +u/K, K of them
    const = adapter.sample(ctx, noise=x, velocity_fn=lambda x_, s_, c, u_b, lat: torch.full_like(u_b, 0.5))
    torch.testing.assert_close(const.actions, x + 0.5, atol=1e-5, rtol=0)


def test_pi0_state_token_option(bases):
    policy, pre, post = bases["pi0"]
    plain = CandidateSampler(policy, pre, post)
    with_state = CandidateSampler(policy, pre, post, keep_state_token=True)
    batch = make_batch(1)
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    a = plain.sample(batch, [PROMPTS[:1]], 2, noise=noise)
    b = with_state.sample(batch, [PROMPTS[:1]], 2, noise=noise)
    assert b.latents.shape[-2] == a.latents.shape[-2] + 1
    torch.testing.assert_close(b.latents[..., 1:, :], a.latents)
    plain.adapter.close()
    with_state.adapter.close()


@pytest.mark.parametrize(
    ("token_agg", "step_agg"),
    [("mean", "first"), ("last", "mean"), ("index:0.5", "last"), ("concat:3", "index:1.0"), ("first", "concat:2")],
)
def test_aggregation_shapes_and_values(token_agg, step_agg):
    steps, batch, tokens, width = 4, (2, 3), 10, 8
    raw = torch.randn(steps, *batch, tokens, width)
    cfg = LatentConfig(token_agg=token_agg, step_agg=step_agg)
    out = aggregate_latents(raw, cfg)
    assert out.shape == (*batch, latent_dim(cfg, width, steps, tokens))

    def pick(x, dim, spec):
        kind, _, arg = spec.partition(":")
        n = x.shape[dim]
        if kind == "mean":
            return [x.mean(dim)]
        idx = {"first": [0], "last": [n - 1]}.get(kind)
        if kind == "index":
            idx = [round(float(arg) * (n - 1))]
        if kind == "concat":
            idx = torch.linspace(0, n - 1, int(arg)).round().long().tolist()
        return [x.select(dim, i) for i in idx]

    expected = torch.cat([t for s_ in pick(raw, 0, step_agg) for t in pick(s_, s_.dim() - 2, token_agg)], dim=-1)
    torch.testing.assert_close(out, expected)


def test_default_aggregation_is_rl2_vla():
    raw = torch.randn(10, 5, 4, 16)
    torch.testing.assert_close(aggregate_latents(raw, LatentConfig()), raw[0].mean(dim=1))


def test_unsupported_base_type(bases):
    class Fake:
        class config:  # noqa: N801
            type = "act"

    with pytest.raises(ValueError, match="no flow-matching adapter for base type 'act'"):
        make_adapter(Fake())

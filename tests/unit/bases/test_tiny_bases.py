"""Tiny pi0 / pi05 / smolvla bases: real LeRobot classes, offline, save/reload exactly like a checkpoint."""

from __future__ import annotations

import pytest
import torch
from conftest import make_batch

from lerobot_rl2.bases.loading import BaseCheckpointError, load_base_policy, load_base_processors
from lerobot_rl2.bases.tiny import TinyVLASpec, build_tiny_policy, tiny_pi_sizes

KINDS = ["pi0", "pi05", "smolvla"]


def _select(policy, pre, post, batch, seed: int = 123):
    policy.reset()
    torch.manual_seed(seed)  # LeRobot's select_action draws its own noise
    with torch.inference_mode():
        return post(policy.select_action(pre(dict(batch))))


@pytest.mark.parametrize("kind", KINDS)
def test_classes_are_lerobots_own(kind, tiny_base_dirs):
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    policy, _ = load_base_policy(tiny_base_dirs[kind])
    expected = {"pi0": PI0Policy, "pi05": PI05Policy, "smolvla": SmolVLAPolicy}[kind]
    assert type(policy) is expected
    n_params = sum(p.numel() for p in policy.parameters())
    assert 1e5 < n_params < 2e6, n_params  # tiny, but a real transformer
    assert not any(p.requires_grad for p in policy.parameters())


@pytest.mark.parametrize("kind", KINDS)
def test_select_action_save_reload_identical(kind, tmp_path):
    """Build in memory, act, save, reload from the directory, act again with the same noise: identical."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_rl2.bases.tiny import make_tiny_base, unit_stats

    save_dir = make_tiny_base(kind, tmp_path / kind, seed=7)
    fresh, spec = build_tiny_policy(kind, tmp_path / "fresh", seed=7)
    stats = unit_stats({**fresh.config.input_features, **fresh.config.output_features})
    with tiny_pi_sizes(spec, tokenizer_dir=save_dir / "tokenizer"):
        pre, post = make_pre_post_processors(fresh.config, dataset_stats=stats)
    fresh.eval()
    batch = make_batch()
    a_fresh = _select(fresh, pre, post, batch)
    assert a_fresh.shape == (2, 7) and torch.isfinite(a_fresh).all()

    reloaded, base_dir = load_base_policy(save_dir)
    pre2, post2 = load_base_processors(base_dir)
    a_reloaded = _select(reloaded, pre2, post2, batch)
    torch.testing.assert_close(a_reloaded, a_fresh, rtol=0, atol=0)
    # different noise gives different actions: the comparison above is not vacuous
    assert not torch.equal(_select(reloaded, pre2, post2, batch, seed=5), a_fresh)


def test_patches_do_not_leak():
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi05 import modeling_pi05

    with tiny_pi_sizes(TinyVLASpec(kind="pi0")):
        assert modeling_pi0.get_gemma_config("gemma_300m").width == 64
    assert modeling_pi0.get_gemma_config("gemma_300m").width == 1024
    assert modeling_pi05.get_gemma_config("gemma_2b").width == 2048


def test_nonexistent_base_path(tmp_path):
    with pytest.raises(BaseCheckpointError, match="does not exist"):
        load_base_policy(tmp_path / "nowhere")

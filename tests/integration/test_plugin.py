"""The `rl2` policy type: discovery by LeRobot, config validation, and save/reload of the wrapper."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import make_batch
from safetensors import safe_open

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors

HEADS = ("steering.", "detector.")  # all an rl2 checkpoint's weights may hold (learned state: rl2_state.json)

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def _run(args: list[str], timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=ENV)


def test_lerobot_discovers_the_plugin_in_a_fresh_interpreter():
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "print(PreTrainedConfig.get_choice_class('rl2').__name__, get_policy_class('rl2').__name__)\n"
    )
    r = _run([sys.executable, "-c", code])
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-2:] == ["RL2Config", "RL2Policy"]


def test_import_registers_rl2():
    r = _run(
        [
            sys.executable,
            "-c",
            "import lerobot_policy_rl2\nfrom lerobot.configs.policies import "
            "PreTrainedConfig\nprint(PreTrainedConfig.get_choice_class('rl2'))",
        ]
    )
    assert r.returncode == 0 and "RL2Config" in r.stdout, r.stderr


def test_lerobot_train_help_parses():
    r = _run([str(BIN / "lerobot-train"), "--policy.type=rl2", "--help"])
    assert r.returncode == 0, r.stderr[-2000:]
    for flag in (
        "--policy.base_policy_path",
        "--policy.steering.algo",
        "--policy.detector.type",
        "--policy.verifier.type",
        "--policy.sampling.num_prompts",
        "--policy.mode",
    ):
        assert flag in r.stdout


def test_config_mirrors_base_chunking(tiny_base_dirs):
    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), push_to_hub=False)
    assert cfg.chunk_size == 10 and cfg.n_action_steps == 10
    assert cfg.action_delta_indices == list(range(10))
    from lerobot_rl2.configuration_rl2 import RL2ConfigError

    with pytest.raises(RL2ConfigError, match="exceeds"):
        RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), n_action_steps=20, push_to_hub=False)


@pytest.mark.parametrize("kind", ["pi0", "pi05", "smolvla"])
def test_rl2_save_reload_identical_actions_and_no_base_weights(kind, tiny_base_dirs, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    policy = RL2Policy(RL2Config(base_policy_path=str(tiny_base_dirs[kind]), device="cpu", push_to_hub=False))
    pre, post = make_rl2_pre_post_processors(policy.config)
    batch = make_batch()
    base_cfg = policy.base.config
    noise = torch.randn(2, base_cfg.chunk_size, base_cfg.max_action_dim, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        a1 = post(policy.select_action(pre(dict(batch)), noise=noise))
    assert a1.shape == (2, 7)

    out = tmp_path / "rl2"
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    with safe_open(str(out / "model.safetensors"), framework="pt") as f:
        keys = list(f.keys())
    assert keys and all(k.startswith(HEADS) for k in keys)
    assert json.loads((out / "config.json").read_text())["base_policy_path"] == str(tiny_base_dirs[kind])

    reloaded = RL2Policy.from_pretrained(out)
    pre2, post2 = make_pre_post_processors(reloaded.config, pretrained_path=str(out))
    with torch.inference_mode():
        a2 = post2(reloaded.select_action(pre2(dict(batch)), noise=noise))
    torch.testing.assert_close(a2, a1, rtol=0, atol=0)
    # the steering head comes back exactly: identical velocities and values
    e = torch.randn(3, policy.steering.obs_dim)
    x = torch.randn(3, policy.steering.act_dim)
    with torch.no_grad():
        torch.testing.assert_close(reloaded.steering.velocity(e, x, 0.3), policy.steering.velocity(e, x, 0.3))
        torch.testing.assert_close(reloaded.steering.value(e, x), policy.steering.value(e, x))
    # the queue replays the chunk: the next action is the chunk's second step, not a re-plan
    with torch.inference_mode():
        a3 = post2(reloaded.select_action(pre2(dict(batch)), noise=noise * 0))
    assert not torch.equal(a3, a2)


def test_base_stays_out_of_registry_but_follows_device_and_mode(tiny_base_dirs):
    policy = RL2Policy(RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), push_to_hub=False))
    assert all(k.startswith(HEADS) for k in policy.state_dict())
    base_ids = {id(p) for p in policy.base.parameters()}
    assert not any(id(p) in base_ids for p in policy.parameters())
    optimized = {id(p) for g in policy.get_optim_params() for p in g["params"]}
    assert optimized and optimized <= {id(p) for p in policy.steering.parameters()}
    policy.train()
    assert policy.training and not policy.base.training
    policy.to(torch.float64)
    assert next(policy.base.parameters()).dtype == torch.float64


def test_make_tiny_base_cli(tmp_path):
    r = _run([str(BIN / "rl2-make-tiny-base"), "--kind=smolvla", f"--output_dir={tmp_path / 'b'}"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "b" / "model.safetensors").is_file()
    policy = RL2Policy(RL2Config(base_policy_path=str(tmp_path / "b"), push_to_hub=False))
    assert policy.config.chunk_size == 10


def test_building_a_policy_draws_nothing_from_the_callers_random_stream(tiny_base_dirs):
    """lerobot-eval seeds before it loads the policy: what a mode samples next must not depend on which heads the
    checkpoint holds (a contrastive verifier, a detector), so that `vanilla` runs of two checkpoints of one base pair
    episode for episode. The heads' initial weights still come from the caller's seed."""
    from lerobot_rl2.configuration_rl2 import VerifierConfig
    from lerobot_rl2.heads.calibration import RL2State

    def build(seed: int, **kw) -> tuple[RL2Policy, torch.Tensor]:
        torch.manual_seed(seed)
        policy = RL2Policy(RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), push_to_hub=False, **kw),
                           **({"rl2_state": RL2State(contrastive_verifier=True)} if kw else {}))  # fmt: skip
        return policy, torch.rand(4)

    torch.manual_seed(0)
    untouched = torch.rand(4)
    plain, after_plain = build(0)
    verified, after_verified = build(0, verifier=VerifierConfig(type="contrastive"))
    torch.testing.assert_close(after_plain, untouched, rtol=0, atol=0)
    torch.testing.assert_close(after_verified, untouched, rtol=0, atol=0)
    assert hasattr(verified, "contrastive") and not hasattr(plain, "contrastive")
    again, _ = build(0)
    other, _ = build(1)
    w = [next(p.steering.parameters()) for p in (plain, again, other)]
    assert torch.equal(w[0], w[1]) and not torch.equal(w[0], w[2])

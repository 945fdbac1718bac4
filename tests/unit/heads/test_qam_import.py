"""Import of a QAM (Flax) checkpoint: same structure as the official release, built here with numpy."""

from __future__ import annotations

import itertools
import json
import math
import pickle

import numpy as np
import pytest
import torch

from lerobot_rl2.heads.qam import SteeringHead
from lerobot_rl2.heads.qam_import import convert_qam_params, find_params, infer_steering_config

OBS, ACT, H, WIDTH, DEPTH, K = 64, 8, 2, 16, 3, 4


def _dense(rng, fan_in, fan_out, k=None):
    shape = (fan_in, fan_out) if k is None else (k, fan_in, fan_out)
    return {
        "kernel": rng.normal(size=shape).astype(np.float32) / math.sqrt(fan_in),
        "bias": rng.normal(size=(*shape[:-2], fan_out)).astype(np.float32) * 0.1,
    }


def _mlp(rng, fan_in, out, k=None, layer_norm=False):
    dims = [fan_in] + [WIDTH] * DEPTH
    tree = {f"Dense_{i}": _dense(rng, a, b, k) for i, (a, b) in enumerate(itertools.pairwise(dims))}
    tree[f"Dense_{DEPTH}"] = _dense(rng, WIDTH, out, k)
    if layer_norm:
        lead = () if k is None else (k,)
        for i in range(DEPTH):
            tree[f"LayerNorm_{i}"] = {
                "scale": 1 + 0.1 * rng.normal(size=(*lead, WIDTH)).astype(np.float32),
                "bias": 0.1 * rng.normal(size=(*lead, WIDTH)).astype(np.float32),
            }
    return tree


def _flax_agent(seed=0):
    """The pickle layout of QAM's save_agent: agent -> network -> params -> modules_<name> -> ..."""
    rng = np.random.default_rng(seed)
    params = {
        "modules_critic": {"value_net": _mlp(rng, OBS + ACT, 1, k=K, layer_norm=True)},
        "modules_actor_fast": {"mlp": _mlp(rng, OBS + ACT + 1, ACT)},
        "modules_actor_slow": {"mlp": _mlp(rng, OBS + ACT + 1, ACT)},
    }
    params["modules_target_critic"] = params["modules_critic"]
    params["modules_target_actor_slow"] = params["modules_actor_slow"]
    return {"agent": {"network": {"params": params, "step": 500000}, "config": {"inv_temp": 0.1}}}


def _flax_mlp(tree, x, layer_norm=False):
    """QAM's Flax MLP in numpy: Dense -> gelu (tanh approximation) -> LayerNorm per hidden layer."""
    n = len([k for k in tree if k.startswith("Dense_")])
    for i in range(n):
        d = tree[f"Dense_{i}"]
        x = x @ d["kernel"] + d["bias"][..., None, :] if d["kernel"].ndim == 3 else x @ d["kernel"] + d["bias"]
        if i < n - 1:
            x = 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))
            if layer_norm:
                ln = tree[f"LayerNorm_{i}"]
                mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
                x = (
                    (x - mu) / np.sqrt(var + 1e-6) * ln["scale"][..., None, :] + ln["bias"][..., None, :]
                    if ln["scale"].ndim == 2
                    else (x - mu) / np.sqrt(var + 1e-6) * ln["scale"] + ln["bias"]
                )
    return x


def test_converted_head_reproduces_the_flax_networks():
    agent = _flax_agent()
    params = find_params(agent)
    cfg, obs_dim = infer_steering_config(params, {"horizon_length": H, "agent": {"inv_temp": 0.1, "flow_steps": 10}})
    assert (obs_dim, cfg.horizon, cfg.action_dims, cfg.num_critics, cfg.hidden_dim, cfg.num_layers) == (
        OBS,
        H,
        ACT // H,
        K,
        WIDTH,
        DEPTH,
    )
    head = SteeringHead(cfg, obs_dim)
    missing, unexpected = head.load_state_dict(convert_qam_params(params), strict=False)
    assert not unexpected and set(missing) == {"updates", "noise_seed"}  # every network, only the counters left

    rng = np.random.default_rng(1)
    e, x, s = rng.normal(size=(5, OBS)), rng.normal(size=(5, ACT)), 0.3
    inp = np.concatenate([e, x, np.full((5, 1), s)], -1).astype(np.float32)
    want_v = _flax_mlp(params["modules_actor_fast"]["mlp"], inp)
    crit_in = np.broadcast_to(np.concatenate([e, x], -1).astype(np.float32), (K, 5, OBS + ACT))
    want_q = _flax_mlp(params["modules_critic"]["value_net"], crit_in, layer_norm=True)[..., 0]
    with torch.no_grad():
        got_v = head.actor(torch.tensor(e, dtype=torch.float32), torch.tensor(x, dtype=torch.float32), s)
        got_q = head.q_values(torch.tensor(e, dtype=torch.float32), torch.tensor(x, dtype=torch.float32))
    np.testing.assert_allclose(got_v.numpy(), want_v, atol=1e-5)
    np.testing.assert_allclose(got_q.numpy(), want_q, atol=1e-5)
    assert head.deployed is head.actor and cfg.inv_temperature == 0.1


def test_import_cli_writes_a_loadable_rl2_checkpoint(tmp_path, tiny_base_dirs):
    """End to end with a tiny pi0 (latent dim 64): the rl2 checkpoint reloads with the imported head."""
    from lerobot_rl2 import RL2Policy
    from lerobot_rl2.scripts.import_qam import ImportQAMConfig, run

    agent = _flax_agent(seed=3)
    (tmp_path / "qam.pkl").write_bytes(pickle.dumps(agent))
    (tmp_path / "flags.json").write_text(json.dumps({"horizon_length": H, "agent": {"inv_temp": 0.1}}))
    out = run(
        ImportQAMConfig(
            pickle=str(tmp_path / "qam.pkl"),
            flags=str(tmp_path / "flags.json"),
            base_policy_path=str(tiny_base_dirs["pi0"]),
            output_dir=str(tmp_path / "rl2"),
        )
    )
    policy = RL2Policy.from_pretrained(out)
    params = find_params(agent)
    e, x = np.ones((1, OBS), np.float32), np.zeros((1, ACT), np.float32)
    want = _flax_mlp(params["modules_actor_fast"]["mlp"], np.concatenate([e, x, [[0.5]]], -1).astype(np.float32))
    with torch.no_grad():
        got = policy.steering.velocity(torch.tensor(e), torch.tensor(x), 0.5)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-5)


def test_latent_size_mismatch_is_a_clear_error(tmp_path, tiny_base_dirs):
    from lerobot_rl2.scripts.import_qam import ImportQAMConfig, run

    (tmp_path / "qam.pkl").write_bytes(pickle.dumps(_flax_agent()))
    (tmp_path / "flags.json").write_text(json.dumps({"horizon_length": H}))
    with pytest.raises(SystemExit, match="expects 64-d latents"):
        run(
            ImportQAMConfig(
                pickle=str(tmp_path / "qam.pkl"),
                flags=str(tmp_path / "flags.json"),
                base_policy_path=str(tiny_base_dirs["smolvla"]),
                output_dir=str(tmp_path / "o"),
            )
        )

"""RL² on an autoregressive OpenVLA-style base (tiny random Llava): Gaussian-perturbation steering, every mode
under lerobot-eval, exact identities of adaptive gating, training through lerobot-train, clear errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import placeholder_state
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
from lerobot_rl2.bases.loading import BaseCheckpointError
from lerobot_rl2.bases.tiny import make_tiny_openvla, piperx_action_stats
from lerobot_rl2.configs import bundled
from lerobot_rl2.configuration_rl2 import MODES
from lerobot_rl2.inference.gaussian import gaussian_perturbation

TASK = "pick up the red cube and put it in the toolbox"
OTHER = "put the carrot on the plate"
REPHRASES = {TASK: ["grab the red block and drop it into the toolbox", "move the red cube to the toolbox"],
             OTHER: ["place the carrot onto the plate", "move the carrot to the plate"]}  # fmt: skip
FEATURES = {
    "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
    "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
    "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
}


@pytest.fixture(scope="module")
def openvla_dir(tmp_path_factory):
    return make_tiny_openvla(tmp_path_factory.mktemp("tiny_openvla"))


@pytest.fixture(scope="module")
def rephrases_file(tmp_path_factory):
    import json

    f = tmp_path_factory.mktemp("reph") / "rephrases.json"
    f.write_text(json.dumps(REPHRASES))
    return str(f)


def _config(base, mode="vanilla", rephrases=None, **kw):
    cfg = RL2Config(base_policy_path=str(base), mode=mode, rephrases_path=rephrases, push_to_hub=False)
    cfg.input_features = dict(FEATURES)
    cfg.steering.horizon, cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 1, 16, 2, 4
    cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = kw.get("p", 3), kw.get("s", 2)
    cfg.sampling.gripper_dim, cfg.sampling.gripper_threshold = 6, 0.035
    cfg.openvla.unnorm_key = kw.get("unnorm")
    return cfg


def _batch(b=2, seed=0, tasks=None):
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.front": torch.rand(b, 3, 32, 32, generator=g),
        "observation.images.wrist": torch.rand(b, 3, 32, 32, generator=g),
        "observation.state": torch.randn(b, 7, generator=g),
        "task": tasks or [TASK] * b,
    }


def _rollout(policy, steps=3, seed=0, tasks=None):
    pre, post = make_rl2_pre_post_processors(policy.config)
    policy.reset()
    torch.manual_seed(seed)
    with torch.inference_mode():
        return torch.stack([post(policy.select_action(pre(_batch(seed=t, tasks=tasks)))) for t in range(steps)])


def test_gaussian_perturbation_fits_each_group_binarizes_the_gripper_and_clips():
    torch.manual_seed(0)
    low, high = torch.tensor([-1.0, -1.0, 0.0]), torch.tensor([1.0, 1.0, 0.07])
    samples = torch.stack([
        torch.stack([torch.linspace(-0.3, 0.1, 9), torch.full((9,), 0.5), torch.linspace(0.02, 0.07, 9)], -1),  # open
        torch.stack([torch.linspace(0.2, 0.4, 9), torch.linspace(0.8, 1.0, 9), torch.full((9,), 0.01)], -1),  # closed
    ])  # fmt: skip
    draws = gaussian_perturbation(samples, 20000, low, high, gripper_dim=2, gripper_threshold=0.035)
    assert draws.shape == (2, 20000, 3)
    # dim 0 of group 0: N(mean, population std) — not the unbiased std, no clipping in play
    mu, sd = samples[0, :, 0].mean(), samples[0, :, 0].std(unbiased=False)
    assert abs(draws[0, :, 0].mean() - mu) < 0.01 and abs(draws[0, :, 0].std() - sd) < 0.01
    assert torch.all(draws[0, :, 1] == 0.5)  # zero variance stays put
    assert torch.all(draws[0, :, 2] == 0.07) and torch.all(draws[1, :, 2] == 0.0)  # gripper: bound on the mean's side
    assert (
        draws.min() >= -1.0 and draws[1, :, 1].max() <= 1.0 and (draws[1, :, 1] == 1.0).any()
    )  # clipped, not resampled


def test_compose_candidates_are_gaussian_draws_of_an_equal_vla_head_mix(openvla_dir, rephrases_file):
    policy = RL2Policy(_config(openvla_dir, "compose_always", rephrases_file))
    planner, sc = policy._planner.generator, policy.config.sampling
    batch = make_rl2_pre_post_processors(policy.config)[0](_batch())
    prompts = [[TASK, *REPHRASES[TASK]]] * 2
    latents = policy.base.latents(batch, prompts)
    torch.manual_seed(3)
    got, w = planner._candidates(batch, prompts, latents, sc.samples_per_prompt, compose=True)
    torch.manual_seed(3)  # the same thing by hand: ceil(9/2) VLA samples + 4 head samples per prompt, then the fit
    vla = policy.base.sample(batch, prompts, math.ceil(sc.gaussian_initial / 2), policy.config.openvla.temperature)
    head = planner._head(latents, sc.gaussian_initial // 2)
    assert vla.shape[2] == 5 and head.shape[2] == 4
    want = gaussian_perturbation(torch.cat([vla, head], 2).flatten(0, 1), sc.gaussian_samples, policy.base.low,
                                 policy.base.high, 6, 0.035).reshape(2, 3, sc.gaussian_samples, 7)  # fmt: skip
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert torch.allclose(w, torch.tensor(5 / 9))
    # the head's samples are whole actions in robot units inside the dataset bounds
    assert head.min() >= policy.base.low.min() and torch.all(head <= policy.base.high)


@pytest.mark.parametrize(
    ("band", "reference", "fallback"),
    [
        (float("inf"), "rephrase", "rephrase"),
        (float("inf"), "vanilla", "vanilla"),
        (float("-inf"), "compose_always", "rephrase"),
    ],
)
def test_adaptive_with_infinite_bands_equals_its_two_branches(openvla_dir, rephrases_file, band, reference, fallback):
    adaptive = RL2Policy(_config(openvla_dir, "compose_adaptive", rephrases_file), rl2_state=placeholder_state())
    adaptive.config.sampling.adaptive_fallback = fallback
    adaptive.set_detector_band(np.full(5, band))
    ref = RL2Policy(_config(openvla_dir, reference, rephrases_file))
    ref.steering.load_state_dict(adaptive.steering.state_dict())
    torch.testing.assert_close(_rollout(adaptive), _rollout(ref), rtol=0, atol=0)
    branch = fallback if band > 0 else "compose"
    assert all(b == branch for t in adaptive.telemetry for b in t.branch)


@pytest.mark.parametrize("fallback", ["rephrase", "vanilla"])
def test_mixed_gating_plans_each_observation_with_its_branch(openvla_dir, rephrases_file, fallback):
    """Two observations, one flagged (its task's band is −∞, the other's +∞): each gets exactly the candidates of its
    branch (M = 32 Gaussian draws vs S samples per prompt, or the base's one greedy action)."""
    policy = RL2Policy(_config(openvla_dir, "compose_adaptive", rephrases_file), rl2_state=placeholder_state())
    policy.config.sampling.adaptive_fallback = fallback
    policy.set_detector_bands({TASK: {0.1: np.full(5, -np.inf)}, "*": {0.1: np.full(5, np.inf)}})
    _rollout(policy, steps=1, tasks=[TASK, OTHER])
    t = policy.telemetry[0]
    assert t.branch == ["compose", fallback]
    assert len(t.extra["weights"][0]) == 3 * 32 and len(t.extra["weights"][1]) == (
        3 * 2 if fallback == "rephrase" else 1
    )
    if fallback == "vanilla":
        assert t.prompt[1] == OTHER


@pytest.mark.parametrize("mode", [m for m in MODES if m != "rbf"])
def test_lerobot_eval_runs_every_mode_on_the_openvla_base(mode, openvla_dir, tmp_path):
    from eval_helpers import lerobot_eval, save_rl2

    cfg = _config(openvla_dir, mode)
    cfg.mode, cfg.rephrases_path = "vanilla", None
    policy = RL2Policy(cfg)
    policy.set_detector_band(np.full(4, 0.5))
    ckpt = save_rl2(policy, tmp_path / "ckpt")

    reph = bundled("rephrases_piperx.yaml")
    info = lerobot_eval(ckpt, tmp_path / "eval", f"--policy.mode={mode}", f"--policy.rephrases_path={reph}",
                        "--policy.sampling.num_prompts=2", "--policy.sampling.samples_per_prompt=2",
                        "--policy.sampling.gaussian_samples=8", task="cube_in_toolbox", episode_length=4)  # fmt: skip
    assert info["overall"]["n_episodes"] == 2


def test_rl2_checkpoint_round_trip_and_actions_inside_bounds(openvla_dir, tmp_path):
    from eval_helpers import save_rl2

    policy = RL2Policy(_config(openvla_dir, "compose_always", p=1, s=4))
    ckpt = save_rl2(policy, tmp_path / "ckpt")
    loaded = RL2Policy.from_pretrained(ckpt)
    assert loaded.is_autoregressive and loaded.config.chunk_size == 1
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v)
    a = _rollout(loaded, steps=4)
    stats = piperx_action_stats()
    assert torch.all(a >= torch.tensor(stats["min"]) - 1e-6) and torch.all(a <= torch.tensor(stats["max"]) + 1e-6)
    g = a[..., 6]
    assert torch.all((g == 0) | (g == torch.tensor(stats["max"][6])))  # Gaussian branch: binarized gripper


def test_lerobot_train_steering_head_on_openvla_latents(openvla_dir, tmp_path):
    """lerobot-train --policy.type=rl2 on the OpenVLA base, latents on the fly (rl2-extract-latents is flow-only)."""
    from test_train_steering import _load, _train
    from toy_data import write_toy_dataset

    write_toy_dataset(tmp_path / "src", episodes=2, length=8)
    out = tmp_path / "run"
    _train(["--policy.type=rl2", f"--policy.base_policy_path={openvla_dir}", "--policy.latent_source=base",
            "--policy.steering.horizon=1", "--policy.steering.hidden_dim=16", "--policy.steering.num_critics=2",
            "--policy.steering.flow_steps=4", "--dataset.repo_id=local/toy", f"--dataset.root={tmp_path / 'src'}",
            "--steps=2", "--batch_size=4", "--save_freq=2", "--num_workers=0", "--policy.push_to_hub=false",
            f"--output_dir={out}", "--wandb.enable=false"])  # fmt: skip
    weights = _load(out / "checkpoints" / "000002" / "pretrained_model")
    assert any(k.startswith("steering.critic.") for k in weights)
    assert weights["steering.actor.mlp.net.0.weight"].shape[1] == 64 + 7 + 1  # OpenVLA latent (64) + action + s


def test_real_time_chunking_is_refused_on_the_openvla_base(openvla_dir):
    """An autoregressive base has no flow to guide: lerobot-rollout's check says no, and a direct call says why."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.rollout.inference.rtc import supports_rtc_inference

    policy = RL2Policy(_config(openvla_dir))
    policy.config.rtc_config = RTCConfig()
    policy.init_rtc_processor()
    assert not policy.supports_rtc() and not supports_rtc_inference(policy)
    pre, _ = make_rl2_pre_post_processors(policy.config)
    with torch.no_grad(), pytest.raises(ValueError, match=r"base is autoregressive \(OpenVLA\): run lerobot-rollout "
                                                            r"with --inference.type=sync"):  # fmt: skip
        policy.predict_action_chunk(pre(_batch()), inference_delay=1, prev_chunk_left_over=torch.zeros(4, 7))


def test_user_errors_on_the_openvla_base_are_clear(openvla_dir, tmp_path):
    with pytest.raises(ValueError, match="autoregressive"):
        RL2Policy(_config(openvla_dir, "rbf", p=1))
    cfg = _config(openvla_dir, p=1)
    cfg.steering.horizon = 4
    with pytest.raises(ValueError, match=r"steering\.horizon=1"):
        RL2Policy(cfg)
    cfg = _config(openvla_dir, p=1)
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    with pytest.raises(ValueError, match="Action dim mismatch"):
        RL2Policy(cfg)
    cfg = _config(openvla_dir, p=1)
    cfg.openvla.image_key = "observation.images.top"
    with pytest.raises(ValueError, match="not a camera here"):
        RL2Policy(cfg)
    # two datasets' stats and no --policy.openvla.unnorm_key
    two = make_tiny_openvla(tmp_path / "two")
    import json

    raw = json.loads((two / "config.json").read_text())
    raw["norm_stats"]["bridge"] = raw["norm_stats"]["piperx"]
    (two / "config.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="unnorm_key"):
        RL2Policy(_config(two, p=1))
    # a tensor missing from the weights: transformers would initialise it randomly (with a warning)
    from safetensors.torch import load_file, save_file

    weights = load_file(str(two / "model.safetensors"))
    weights.pop(next(k for k in weights if "layers.1." in k))
    save_file(weights, str(two / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(FileNotFoundError, match="partly random"):
        RL2Policy(_config(two, p=1, unnorm="piperx"))
    # weights missing altogether
    (two / "model.safetensors").unlink()
    with pytest.raises(BaseCheckpointError, match=r"model\.safetensors"):
        RL2Policy(_config(two, p=1))

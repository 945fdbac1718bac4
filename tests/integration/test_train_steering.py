"""Training the steering head through lerobot-train: precomputed vs on-the-fly latents, checkpoints, resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from toy_data import write_toy_dataset

HEADS = ("steering.", "detector.")  # all an rl2 checkpoint's weights may hold (learned state: rl2_state.json)

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
HEAD = ["--policy.steering.hidden_dim=32", "--policy.steering.num_layers=2", "--policy.steering.num_critics=2",
        "--policy.steering.flow_steps=4"]  # fmt: skip


@pytest.fixture(scope="module")
def latent_dataset(tiny_base_dirs, tmp_path_factory):
    from lerobot_rl2.scripts.extract_latents import ExtractLatentsConfig, run

    root = tmp_path_factory.mktemp("train")
    write_toy_dataset(root / "src", episodes=3, length=12)
    out = run(ExtractLatentsConfig(repo_id="local/toy", root=str(root / "src"),
                                   base_policy_path=str(tiny_base_dirs["smolvla"]), output_dir=str(root / "lat"),
                                   batch_size=6))  # fmt: skip
    return out


def _train(args, timeout=600):
    r = subprocess.run([str(BIN / "lerobot-train"), *args], capture_output=True, text=True, env=ENV, timeout=timeout)
    assert r.returncode == 0, r.stderr[-4000:]
    return r


def test_lerobot_train_saves_heads_only_and_resumes(latent_dataset, tiny_base_dirs, tmp_path):
    out = tmp_path / "run"
    _train(["--policy.type=rl2", f"--policy.base_policy_path={tiny_base_dirs['smolvla']}", *HEAD,
            "--dataset.repo_id=local/toy_rl2_latents", f"--dataset.root={latent_dataset}", "--steps=4",
            "--batch_size=4", "--save_freq=2", "--num_workers=0", "--policy.push_to_hub=false",
            f"--output_dir={out}", "--log_freq=1", "--wandb.enable=false"])  # fmt: skip
    ckpt = out / "checkpoints" / "000004" / "pretrained_model"
    with safe_open(str(ckpt / "model.safetensors"), framework="pt") as f:
        keys = list(f.keys())
    assert keys and all(k.startswith(HEADS) for k in keys), keys[:5]
    assert any(k.startswith("steering.critic.") for k in keys) and any(
        k.startswith("steering.target_prior") for k in keys
    )
    step4 = {k: v.clone() for k, v in _load(ckpt).items()}

    _train([f"--config_path={ckpt / 'train_config.json'}", "--resume=true", "--steps=6", "--save_freq=2"])
    state = json.loads((out / "checkpoints" / "000006" / "training_state" / "training_step.json").read_text())
    assert state["step"] == 6
    step6 = _load(out / "checkpoints" / "000006" / "pretrained_model")
    assert any(not torch.equal(step4[k], step6[k]) for k in step4)  # it kept training


def _load(d):
    from safetensors.torch import load_file

    return load_file(str(d / "model.safetensors"))


def test_missing_latent_columns_is_a_clear_error(tiny_base_dirs, tmp_path):
    write_toy_dataset(tmp_path / "plain", episodes=1, length=6)
    r = subprocess.run(
        [str(BIN / "lerobot-train"), "--policy.type=rl2", f"--policy.base_policy_path={tiny_base_dirs['smolvla']}",
         "--dataset.repo_id=local/toy", f"--dataset.root={tmp_path / 'plain'}", "--steps=1", "--batch_size=2",
         "--num_workers=0", "--policy.push_to_hub=false", f"--output_dir={tmp_path / 'o'}", "--wandb.enable=false"],
        capture_output=True, text=True, env=ENV, timeout=600,
    )  # fmt: skip
    assert r.returncode != 0 and "rl2-extract-latents" in r.stderr and "latent_source=base" in r.stderr


def test_on_the_fly_latents_equal_precomputed(latent_dataset, tiny_base_dirs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from lerobot.utils.constants import ACTION

    from lerobot_rl2 import RL2Config

    meta = LeRobotDatasetMetadata("local/toy_rl2_latents", root=latent_dataset)
    policies = {}
    for source in ("dataset", "base"):
        cfg = RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), latent_source=source, push_to_hub=False)
        cfg.steering.hidden_dim, cfg.steering.num_critics = 32, 2
        policies[source] = make_policy(cfg, ds_meta=meta)
    fps, h, chunk = meta.fps, 4, policies["base"].config.chunk_size
    obs_keys = [k for k in meta.features if k.startswith("observation.")]
    deltas = {ACTION: [i / fps for i in range(chunk)], **{k: [0.0, h / fps] for k in obs_keys}}
    ds_fly = LeRobotDataset("local/toy_rl2_latents", root=latent_dataset, delta_timestamps=deltas)
    ds_pre = LeRobotDataset("local/toy_rl2_latents", root=latent_dataset,
                            delta_timestamps={ACTION: deltas[ACTION]})  # fmt: skip
    idx = [0, 5, 9, 11, 12, 30, 35]  # includes frames whose chunk crosses the episode end
    fly = policies["base"].steering_batch(torch.utils.data.default_collate([ds_fly[i] for i in idx]))
    pre = policies["dataset"].steering_batch(torch.utils.data.default_collate([ds_pre[i] for i in idx]))
    for name in ("obs", "next_obs", "actions", "chunk_reward", "next_mask", "valid"):
        torch.testing.assert_close(getattr(fly, name), getattr(pre, name), atol=1e-5, rtol=1e-5, msg=name)
    assert pre.next_mask.min() == 0 and pre.next_mask.max() == 1  # both terminal and bootstrapped frames
    # QAM's valid[..., -1]: the head's H actions all inside the episode (frame index + H <= the episode's end)
    horizon = policies["dataset"].config.steering.horizon
    ends = [int(e) for e in meta.episodes["dataset_to_index"]]
    expected = [float(i + horizon <= next(e for e in ends if i < e)) for i in idx]
    assert pre.valid.tolist() == expected and 0.0 in expected and 1.0 in expected


@pytest.mark.parametrize("algo", ["qam", "bc", "cql"])
def test_every_algo_takes_an_optimizer_step(algo, latent_dataset, tiny_base_dirs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from lerobot.utils.constants import ACTION

    from lerobot_rl2 import RL2Config

    meta = LeRobotDatasetMetadata("local/toy_rl2_latents", root=latent_dataset)
    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), push_to_hub=False)
    cfg.steering.algo, cfg.steering.hidden_dim, cfg.steering.num_critics = algo, 32, 2
    policy = make_policy(cfg, ds_meta=meta)
    ds = LeRobotDataset(
        "local/toy_rl2_latents",
        root=latent_dataset,
        delta_timestamps={ACTION: [i / meta.fps for i in range(policy.config.chunk_size)]},
    )
    batch = torch.utils.data.default_collate([ds[i] for i in range(8)])
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    policy.train()
    loss, info = policy.forward(batch)
    loss.backward()
    opt.step()
    policy.update()
    assert torch.isfinite(loss) and "critic_loss" in info
    changed = {k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])}
    assert any(k.startswith("steering.critic.") for k in changed)
    assert any(k.startswith("steering.target_critic.") for k in changed)  # EMA update ran


def test_two_process_training_through_accelerate(latent_dataset, tiny_base_dirs, tmp_path):
    """LeRobot's multi-GPU path (accelerate + DDP), exercised with two CPU processes."""
    out = tmp_path / "ddp"
    cmd = [str(BIN / "accelerate"), "launch", "--cpu", "--num_processes=2", "--num_machines=1", "--mixed_precision=no",
           "--dynamo_backend=no", str(BIN / "lerobot-train"), "--policy.type=rl2",
           f"--policy.base_policy_path={tiny_base_dirs['smolvla']}", *HEAD, "--dataset.repo_id=local/toy_rl2_latents",
           f"--dataset.root={latent_dataset}", "--steps=4", "--batch_size=4", "--save_freq=4", "--num_workers=0",
           "--policy.push_to_hub=false", f"--output_dir={out}", "--wandb.enable=false"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    with safe_open(str(out / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors"), framework="pt") as f:
        assert all(k.startswith(HEADS) for k in f.keys())  # noqa: SIM118


def test_latents_without_images_train_and_the_checkpoint_keeps_the_base_cameras(tiny_base_dirs, tmp_path):
    """--keep_images=false: the derived dataset has no camera columns (fast data loading), lerobot-train trains the
    head from it, and the saved policy still declares the base's cameras and acts in the env from images."""
    from eval_helpers import lerobot_eval
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.scripts.extract_latents import ExtractLatentsConfig, run

    write_toy_dataset(tmp_path / "src", episodes=3, length=12)
    lat = run(ExtractLatentsConfig(repo_id="local/toy", root=str(tmp_path / "src"), keep_images=False,
                                   base_policy_path=str(tiny_base_dirs["smolvla"]), output_dir=str(tmp_path / "lat"),
                                   batch_size=6))  # fmt: skip
    ds = LeRobotDataset("local/toy_rl2_latents", root=lat)
    assert not [k for k in ds.features if k.startswith("observation.images.")]
    assert len(ds) == 36 and "observation.rl2.latent" in ds[0]
    assert json.loads((lat / "meta" / "rl2_latents.json").read_text())["cameras_dropped"] == [
        "observation.images.front", "observation.images.wrist"]  # fmt: skip

    out = tmp_path / "run"
    _train(["--policy.type=rl2", f"--policy.base_policy_path={tiny_base_dirs['smolvla']}", *HEAD,
            "--dataset.repo_id=local/toy_rl2_latents", f"--dataset.root={lat}", "--steps=2", "--batch_size=4",
            "--save_freq=2", "--num_workers=0", "--policy.push_to_hub=false", f"--output_dir={out}",
            "--wandb.enable=false"])  # fmt: skip
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    features = json.loads((ckpt / "config.json").read_text())["input_features"]
    assert {"observation.images.front", "observation.images.wrist", "observation.state"} <= set(features)
    info = lerobot_eval(ckpt, tmp_path / "eval", "--env.image_size=32", episodes=1, episode_length=4)
    assert info["overall"]["n_episodes"] == 1


def test_latents_of_another_base_are_refused_at_training(latent_dataset, tmp_path):
    """The latents' metadata records the base's weights: a head is never trained on another base's latents."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_rl2 import RL2Config
    from lerobot_rl2.bases.tiny import make_tiny_base

    other = make_tiny_base("smolvla", tmp_path / "other", seed=2)  # same architecture, other weights
    meta = LeRobotDatasetMetadata("local/toy_rl2_latents", root=latent_dataset)
    cfg = RL2Config(base_policy_path=str(other), push_to_hub=False)
    with pytest.raises(ValueError, match=r"were extracted from the base .* \(weights fingerprint [0-9a-f]{16}\), and "
                                         r"this policy's base .*other' has fingerprint [0-9a-f]{16}: a head trained "
                                         r"on them would steer another VLA"):  # fmt: skip
        make_policy(cfg, ds_meta=meta)


def test_lerobot_train_killed_mid_run_resumes_to_the_uninterrupted_weights(latent_dataset, tiny_base_dirs, tmp_path):
    """SIGKILL after step 4's checkpoint, at step 5; `--resume=true` from the last checkpoint ends at step 6 with the
    weights an uninterrupted run has (LeRobot restores the RNG and the sampler's position; the heads draw all their
    noise from torch's RNG)."""
    from lerobot_rl2.data.recording import FAULT_ENV

    def train(out: Path, *extra: str, fault: str | None = None) -> subprocess.CompletedProcess:
        env = {k: v for k, v in ENV.items() if k != FAULT_ENV} | ({FAULT_ENV: fault} if fault else {})
        args = extra or ("--policy.type=rl2", f"--policy.base_policy_path={tiny_base_dirs['smolvla']}", *HEAD,
                         "--dataset.repo_id=local/toy_rl2_latents", f"--dataset.root={latent_dataset}", "--steps=6",
                         "--batch_size=4", "--save_freq=2", "--num_workers=0", "--policy.push_to_hub=false",
                         f"--output_dir={out}", "--wandb.enable=false", "--seed=3")  # fmt: skip
        return subprocess.run([str(BIN / "lerobot-train"), *args], capture_output=True, text=True, env=env,
                              timeout=600)  # fmt: skip

    assert (r := train(tmp_path / "straight")).returncode == 0, r.stderr[-3000:]
    killed = train(tmp_path / "killed", fault="train_step:5")
    assert killed.returncode == -9, killed.stderr[-2000:]
    last = tmp_path / "killed" / "checkpoints" / "last" / "pretrained_model"
    assert last.resolve().parent.name == "000004"
    r = train(tmp_path / "killed", f"--config_path={last / 'train_config.json'}", "--resume=true")
    assert r.returncode == 0, r.stderr[-3000:]
    want = _load(tmp_path / "straight" / "checkpoints" / "000006" / "pretrained_model")
    got = _load(tmp_path / "killed" / "checkpoints" / "000006" / "pretrained_model")
    assert want.keys() == got.keys()
    diff = {k: float((want[k].float() - got[k].float()).abs().max()) for k in want if not torch.equal(want[k], got[k])}
    assert not diff, diff

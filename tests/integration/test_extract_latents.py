"""rl2-extract-latents: derived dataset, offline-RL targets, resume after a kill, sharding, clear errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from toy_data import write_toy_dataset

from lerobot_rl2.data.extraction import (
    BASE_ACTION,
    CHUNK_REWARD,
    LATENT,
    NEXT_LATENT,
    NEXT_MASK,
    LatentExtractor,
    RewardConvention,
    chunked_td,
    convention_rewards,
    episode_ends,
    offline_rl_targets,
)

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy") / "ds"
    write_toy_dataset(root, episodes=3, length=10)
    return root


def _cli(args, check=True):
    r = subprocess.run([str(BIN / "rl2-extract-latents"), *args], capture_output=True, text=True, env=ENV, timeout=600)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def _load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/toy_rl2_latents", root=root)


def _columns(ds):
    hf = ds.hf_dataset.with_format("numpy")
    return {k: np.asarray(hf[k]) for k in (LATENT, NEXT_LATENT, CHUNK_REWARD, NEXT_MASK, BASE_ACTION, "index")}


@pytest.fixture(scope="module")
def uninterrupted(toy_dataset, tiny_base_dirs, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "out"
    _cli(["--repo_id=local/toy", f"--root={toy_dataset}", f"--base_policy_path={tiny_base_dirs['pi0']}",
          f"--output_dir={out}", "--batch_size=4"])  # fmt: skip
    return out


def test_derived_dataset_has_one_row_per_frame_and_right_values(uninterrupted, toy_dataset, tiny_base_dirs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.bases.loading import load_base_policy, load_base_processors
    from lerobot_rl2.configuration_rl2 import LatentConfig

    src = LeRobotDataset("local/toy", root=toy_dataset)
    ds = _load(uninterrupted)
    cols = _columns(ds)
    assert len(ds) == len(src) == 30
    assert sorted(cols["index"].tolist()) == list(range(30))
    assert cols[LATENT].shape == (30, 64) and np.isfinite(cols[LATENT]).all()
    assert cols[BASE_ACTION].shape == (30, 10 * 7)
    assert LATENT in ds.meta.stats and BASE_ACTION in ds.meta.stats
    # the same frame through the extractor alone (batch of 1) gives the stored latent
    policy, d = load_base_policy(tiny_base_dirs["pi0"])
    ext = LatentExtractor(policy, *load_base_processors(d), LatentConfig())
    frame = torch.utils.data.default_collate([src[7]])
    latent, base_action = ext(frame, [7])
    np.testing.assert_allclose(latent[0].numpy(), cols[LATENT][7], atol=1e-5)
    np.testing.assert_allclose(base_action[0].numpy().reshape(-1), cols[BASE_ACTION][7], atol=1e-5)
    # next latent is H=4 frames later within the episode, clamped at its end
    np.testing.assert_array_equal(cols[NEXT_LATENT][0], cols[LATENT][4])
    np.testing.assert_array_equal(cols[NEXT_LATENT][8], cols[LATENT][9])
    # original columns are carried over
    np.testing.assert_array_equal(ds[3]["action"].numpy(), src[3]["action"].numpy())


def test_kill_and_resume_gives_identical_output(uninterrupted, toy_dataset, tiny_base_dirs, tmp_path):
    out = tmp_path / "out"
    args = ["--repo_id=local/toy", f"--root={toy_dataset}", f"--base_policy_path={tiny_base_dirs['pi0']}",
            f"--output_dir={out}", "--batch_size=4"]  # fmt: skip
    r = _cli([*args, "--stop_after_batches=3"], check=False)
    assert r.returncode == -9  # SIGKILLed mid-way
    parts = sorted((tmp_path / "out.parts").glob("batch-*.safetensors"))
    assert len(parts) == 3 and not out.exists()
    _cli(args)
    a, b = _columns(_load(uninterrupted)), _columns(_load(out))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert len(b["index"]) == len(set(b["index"].tolist())) == 30


def test_sharded_with_accelerate_equals_single_process(uninterrupted, toy_dataset, tiny_base_dirs, tmp_path):
    out = tmp_path / "out"
    cmd = [str(BIN / "accelerate"), "launch", "--cpu", "--num_processes=2", "--num_machines=1",
           "--mixed_precision=no", "--dynamo_backend=no", str(BIN / "rl2-extract-latents"),
           "--repo_id=local/toy", f"--root={toy_dataset}", f"--base_policy_path={tiny_base_dirs['pi0']}",
           f"--output_dir={out}", "--batch_size=4"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = _columns(_load(uninterrupted)), _columns(_load(out))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-6)


def test_reward_convention_and_chunked_targets():
    episode_index = np.array([0] * 6 + [1] * 5)
    reward, done = convention_rewards(episode_index, RewardConvention())
    np.testing.assert_array_equal(reward, [-1, -1, -1, 0, 0, 0, -1, -1, 0, 0, 0])
    np.testing.assert_array_equal(done, [0, 0, 0, 1, 1, 1, 0, 0, 1, 1, 1])
    lat = np.arange(11, dtype=np.float32)[:, None]
    g = 0.9
    t = offline_rl_targets(lat, reward, done, episode_index, horizon=4, discount=g)
    # frame 0: rewards -1,-1,-1 then terminal 0 at frame 3 -> no bootstrap
    assert t[CHUNK_REWARD][0, 0] == pytest.approx(-(1 + g + g**2))
    assert t[NEXT_MASK][0, 0] == 0
    # frame 6 (episode 1): -1, -1, then terminal
    assert t[CHUNK_REWARD][6, 0] == pytest.approx(-(1 + g)) and t[NEXT_MASK][6, 0] == 0
    np.testing.assert_array_equal(t[NEXT_LATENT][:, 0], [4, 5, 5, 5, 5, 5, 10, 10, 10, 10, 10])


def _chunked_td_by_hand(reward, done, episode_index, index, horizon, discount):
    """Frame by frame, as the method states it: sum until the first terminal or the episode's end."""
    end = max(j for j in range(len(episode_index)) if episode_index[j] == episode_index[index])
    total, alive = 0.0, True
    for i in range(horizon):
        if index + i > end:
            break
        total += discount**i * reward[index + i]
        if done[index + i]:
            alive = False
            break
    return total, float(alive), min(index + horizon, end)


def test_chunked_td_matches_the_frame_by_frame_definition():
    rng = np.random.default_rng(0)
    episode_index = np.repeat(np.arange(7), rng.integers(1, 9, 7))
    reward, done = rng.normal(size=len(episode_index)), rng.random(len(episode_index)) < 0.2
    ends = episode_ends(episode_index)
    for horizon in (1, 3, 5):
        got = chunked_td(reward, done, ends, np.arange(len(reward)), horizon, 0.9)
        for t in range(len(reward)):
            want = _chunked_td_by_hand(reward, done, episode_index, t, horizon, 0.9)
            assert (got[0][t], got[1][t], got[2][t]) == (pytest.approx(want[0], rel=1e-6), want[1], want[2])
    with pytest.raises(ValueError, match="episode 0 is not contiguous"):
        episode_ends(np.array([0, 0, 1, 0]))


def test_no_terminal_means_bootstrap():
    episode_index = np.zeros(8, dtype=int)
    reward, done = convention_rewards(episode_index, RewardConvention(terminal_steps=0))
    t = offline_rl_targets(np.zeros((8, 2), np.float32), reward, done, episode_index, horizon=3, discount=0.5)
    assert t[CHUNK_REWARD][0, 0] == pytest.approx(-1.75) and t[NEXT_MASK][0, 0] == 1


def test_missing_camera_is_a_clear_error(tiny_base_dirs, tmp_path):
    root = tmp_path / "one_cam"
    write_toy_dataset(root, episodes=1, length=4, cameras=("front",))
    r = _cli(["--repo_id=local/toy", f"--root={root}", f"--base_policy_path={tiny_base_dirs['pi0']}",
              f"--output_dir={tmp_path / 'o'}"], check=False)  # fmt: skip
    assert r.returncode != 0 and "needs 'observation.images.wrist'" in r.stderr


def test_action_dim_mismatch_is_a_clear_error(tiny_base_dirs, tmp_path):
    root = tmp_path / "six_dof"
    write_toy_dataset(root, episodes=1, length=4, action_dim=6)
    r = _cli(["--repo_id=local/toy", f"--root={root}", f"--base_policy_path={tiny_base_dirs['pi0']}",
              f"--output_dir={tmp_path / 'o'}"], check=False)  # fmt: skip
    assert r.returncode != 0 and "Action dim mismatch" in r.stderr


def test_a_finished_output_from_another_base_is_refused_naming_both(uninterrupted, toy_dataset, tiny_base_dirs):
    """Extracting into a finished output with another base used to return the old latents without a word."""
    r = _cli(["--repo_id=local/toy", f"--root={toy_dataset}", f"--base_policy_path={tiny_base_dirs['pi05']}",
              f"--output_dir={uninterrupted}", "--batch_size=4"], check=False)  # fmt: skip
    assert r.returncode != 0
    assert f"{uninterrupted} holds rl2 latents made from other inputs or settings" in r.stderr
    # the weights decide, not where they lie (a moved run keeps its latents): the fingerprints are named
    assert "base_fingerprint: '" in r.stderr and "another --output_dir" in r.stderr
    assert "base_policy_path: " not in r.stderr
    same = _cli(["--repo_id=local/toy", f"--root={toy_dataset}", f"--base_policy_path={tiny_base_dirs['pi0']}",
                 f"--output_dir={uninterrupted}", "--batch_size=8"])  # fmt: skip
    assert "already complete (same inputs)" in same.stdout  # the batch size does not change a finished dataset


def test_resuming_with_another_batch_size_or_base_is_refused(toy_dataset, tiny_base_dirs, tmp_path):
    """Resuming with another base (same latent size) used to mix two bases' latents in one dataset."""
    args = ["--repo_id=local/toy", f"--root={toy_dataset}", f"--output_dir={tmp_path / 'out'}"]
    r = _cli([*args, f"--base_policy_path={tiny_base_dirs['pi0']}", "--batch_size=4", "--stop_after_batches=1"],
             check=False)  # fmt: skip
    assert r.returncode == -9
    r = _cli([*args, f"--base_policy_path={tiny_base_dirs['pi0']}", "--batch_size=8"], check=False)
    assert r.returncode != 0 and "latent batches made from other inputs or settings (batch_size: 4 there, 8 now)" \
        in r.stderr  # fmt: skip
    r = _cli([*args, f"--base_policy_path={tiny_base_dirs['pi05']}", "--batch_size=4"], check=False)
    assert r.returncode != 0 and "base_fingerprint: " in r.stderr and f"delete {tmp_path / 'out.parts'}" in r.stderr
    assert len(list((tmp_path / "out.parts").glob("batch-*.safetensors"))) == 1  # nothing was added to them

"""Bad inputs get a clear, early error that names the input and what to do (no Hub detour, no silent fallback)."""

from __future__ import annotations

import types

import numpy as np
import pytest

from lerobot_rl2.latent_extraction import RewardConvention, convention_rewards
from lerobot_rl2.modeling_rl2 import RL2Policy
from lerobot_rl2.recording import RecordingError
from lerobot_rl2.scripts.common import open_dataset


def test_a_local_dataset_root_that_does_not_exist_is_named_not_sent_to_the_hub(tmp_path):
    msg = rf"--root={tmp_path / 'nope'} does not exist: give the folder of a local LeRobotDataset \(the one that holds"
    with pytest.raises(FileNotFoundError, match=msg):
        open_dataset("local/x", tmp_path / "nope", "--root")


def test_a_folder_that_is_not_a_dataset_or_half_written_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"--dataset_root=.*empty is not a LeRobotDataset: it has no "
                                                r"meta/info.json"):  # fmt: skip
        open_dataset("local/x", tmp_path / "empty", "--dataset_root")
    (tmp_path / "half" / "meta").mkdir(parents=True)
    (tmp_path / "half" / "meta" / "info.json").write_text('{"total_episodes": 2, "total_frames": 10}')
    with pytest.raises(RecordingError, match=r"half holds a partly written LeRobotDataset \(info.json: 2 episodes, "
                                             r"10 frames; on disk: 0 indexed episodes, 0 frames\)"):  # fmt: skip
        open_dataset("local/x", tmp_path / "half", "--root")


def _meta(lengths: list[int], **features) -> types.SimpleNamespace:
    to = np.cumsum(lengths)
    return types.SimpleNamespace(features=features, episodes={"dataset_from_index": list(to - lengths),
                                                              "dataset_to_index": list(to)})  # fmt: skip


def test_on_the_fly_targets_refuse_a_dataset_with_its_own_rewards():
    with pytest.raises(ValueError, match=r"this dataset has its own next.reward: extract its latents with "
                                         r"rl2-extract-latents"):  # fmt: skip
        RL2Policy._td_table(types.SimpleNamespace(), _meta([3, 4], **{"next.reward": {}}))
    reward, done, ends = RL2Policy._td_table(types.SimpleNamespace(), _meta([3, 4]))
    want_reward, want_done = convention_rewards(np.array([0, 0, 0, 1, 1, 1, 1]), RewardConvention())
    np.testing.assert_array_equal(reward, want_reward)
    np.testing.assert_array_equal(done, want_done)
    np.testing.assert_array_equal(ends, [2, 2, 2, 6, 6, 6, 6])

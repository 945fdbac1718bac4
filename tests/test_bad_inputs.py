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


def _meta(lengths: list[int], root=None, **features) -> types.SimpleNamespace:
    to = np.cumsum(lengths)
    return types.SimpleNamespace(root=root, features=features, episodes={"dataset_from_index": list(to - lengths),
                                                                         "dataset_to_index": list(to)})  # fmt: skip


def _write_rewards(root, reward, done=None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "data" / "chunk-000").mkdir(parents=True)
    cols = {"index": list(range(len(reward)))[::-1], "next.reward": list(reward)[::-1]}  # stored out of order
    if done is not None:
        cols["next.done"] = list(done)[::-1]
    pq.write_table(pa.table(cols), root / "data" / "chunk-000" / "file-000.parquet")


def test_on_the_fly_targets_use_the_datasets_rewards_or_the_convention(tmp_path):
    reward, done, ends = RL2Policy._td_table(types.SimpleNamespace(), _meta([3, 4]))
    want_reward, want_done = convention_rewards(np.array([0, 0, 0, 1, 1, 1, 1]), RewardConvention())
    np.testing.assert_array_equal(reward, want_reward)
    np.testing.assert_array_equal(done, want_done)
    np.testing.assert_array_equal(ends, [2, 2, 2, 6, 6, 6, 6])
    own = [0.5, 1.0, 2.0, 0.0, 0.0, 3.0, 1.0]
    _write_rewards(tmp_path / "own", own, [0, 0, 1, 0, 0, 0, 1])
    reward, done, _ = RL2Policy._td_table(
        types.SimpleNamespace(), _meta([3, 4], tmp_path / "own", **{"next.reward": {}})
    )
    np.testing.assert_array_equal(reward, own)
    np.testing.assert_array_equal(done, [0, 0, 1, 0, 0, 0, 1])
    _write_rewards(tmp_path / "half", own)
    with pytest.raises(ValueError, match=r"half has next.reward but no next.done: chunked-TD targets need both"):
        RL2Policy._td_table(types.SimpleNamespace(), _meta([3, 4], tmp_path / "half", **{"next.reward": {}}))

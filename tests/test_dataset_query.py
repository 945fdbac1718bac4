"""The plugin's LeRobotDataset delta query (lerobot_rl2.dataset_query) returns what LeRobot's own query returns."""

from __future__ import annotations

import pytest
import torch
from toy_data import write_toy_dataset

import lerobot_rl2  # noqa: F401  (installs the query)
from lerobot_rl2.dataset_query import OPT_OUT_ENV, column_query, install


def _items(ds, indices):
    return [ds[i] for i in indices]


def _assert_same(a: list[dict], b: list[dict]) -> None:
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            if torch.is_tensor(x[k]):
                assert x[k].dtype == y[k].dtype and torch.equal(x[k], y[k]), k
            else:
                assert x[k] == y[k], k


@pytest.mark.parametrize("episodes", [None, [1, 2]])  # [1, 2]: the episode-filtered (relative index) path
def test_column_query_returns_lerobots_tensors(tmp_path, monkeypatch, episodes):
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert DatasetReader._query_hf_dataset is column_query  # the plugin installed it
    write_toy_dataset(tmp_path / "toy", episodes=3, length=12)
    # an action chunk running past the episode end (padded) and a state history before its start
    delta = {"action": [i / 10 for i in range(6)], "observation.state": [-0.2, -0.1, 0.0]}
    ds = LeRobotDataset("local/toy", root=tmp_path / "toy", delta_timestamps=delta, episodes=episodes)
    indices = list(range(len(ds)))
    ours = _items(ds, indices)
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", DatasetReader._lerobot_query_hf_dataset)
    theirs = _items(ds, indices)
    _assert_same(ours, theirs)
    assert ours[-1]["action_is_pad"].any() and ours[0]["observation.state_is_pad"].any()
    assert ours[0]["action"].shape == (6, 7) and ours[0]["observation.state"].shape == (3, 7)


def test_install_can_be_opted_out(monkeypatch):
    from lerobot.datasets.dataset_reader import DatasetReader

    monkeypatch.setenv(OPT_OUT_ENV, "1")
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", DatasetReader._lerobot_query_hf_dataset)
    assert install() is False
    assert DatasetReader._query_hf_dataset is DatasetReader._lerobot_query_hf_dataset
    monkeypatch.delenv(OPT_OUT_ENV)
    assert install() is True and DatasetReader._query_hf_dataset is column_query

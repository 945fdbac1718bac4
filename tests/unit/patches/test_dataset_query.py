"""The plugin's LeRobotDataset delta query (lerobot_rl2.patches.dataset_query) returns what LeRobot's own query
returns."""

from __future__ import annotations

import pytest
import torch
from toy_data import write_toy_dataset

from lerobot_rl2.patches import install
from lerobot_rl2.patches.dataset_query import column_query

install("dataset_query")  # what the rl2-* commands and an RL2Policy do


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

    from lerobot_rl2.patches import dataset_query

    assert DatasetReader._query_hf_dataset is column_query  # the plugin installed it
    monkeypatch.setattr(dataset_query, "PRELOAD_MAX_BYTES", 0)  # the one-column views (rows read from disk)
    write_toy_dataset(tmp_path / "toy", episodes=3, length=12)
    # an action chunk running past the episode end (padded) and a state history before its start
    delta = {"action": [i / 10 for i in range(6)], "observation.state": [-0.2, -0.1, 0.0]}
    ds = LeRobotDataset("local/toy", root=tmp_path / "toy", delta_timestamps=delta, episodes=episodes)
    indices = list(range(len(ds)))
    ours = _items(ds, indices)
    monkeypatch.setattr(DatasetReader, "get_item", DatasetReader._lerobot_get_item)
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", DatasetReader._lerobot_query_hf_dataset)
    monkeypatch.setattr(DatasetReader, "_get_query_indices", DatasetReader._lerobot_get_query_indices)
    theirs = _items(ds, indices)
    _assert_same(ours, theirs)
    assert ours[-1]["action_is_pad"].any() and ours[0]["observation.state_is_pad"].any()
    assert ours[0]["action"].shape == (6, 7) and ours[0]["observation.state"].shape == (3, 7)


def test_importing_the_plugin_changes_nothing_in_lerobot_unless_asked(tmp_path):
    """An ACT user with the plugin installed trains on LeRobot's own code: importing the plugin (as LeRobot's plugin
    discovery does) leaves DatasetReader and the Meta-World env LeRobot's; LEROBOT_RL2_PATCHES asks for them, and an
    unknown name is refused with the names there are."""
    import os
    import subprocess
    import sys

    probe = (
        "from lerobot.utils.import_utils import register_third_party_plugins; register_third_party_plugins()\n"
        "from lerobot.configs.policies import PreTrainedConfig; PreTrainedConfig.get_choice_class('rl2')\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "from lerobot.envs.configs import MetaworldEnv\n"
        "print(DatasetReader._query_hf_dataset.__module__, getattr(MetaworldEnv.create_envs, '_rl2_compat', False))"
    )
    env = {k: v for k, v in os.environ.items() if k != "LEROBOT_RL2_PATCHES"}

    def run(code: str = probe, **extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**env, **extra},
                              cwd=tmp_path, timeout=300)  # fmt: skip

    plain = run()
    assert plain.returncode == 0, plain.stderr[-2000:]
    assert plain.stdout.split() == ["lerobot.datasets.dataset_reader", "False"]
    asked = run(LEROBOT_RL2_PATCHES="dataset_query,metaworld")
    assert asked.returncode == 0 and asked.stdout.split() == ["lerobot_rl2.patches.dataset_query", "True"], asked.stderr
    bad = run("import lerobot_rl2", LEROBOT_RL2_PATCHES="dataset_query,fast_everything")
    assert bad.returncode != 0 and "names ['fast_everything']; give a comma-separated subset of" in bad.stderr


def test_quiet_codecs_makes_lerobots_torchcodec_warning_one_line_once(caplog):
    import logging

    from lerobot_rl2.patches import CODEC_LINE, _OneLineCodecWarning, install

    log = logging.getLogger("lerobot.utils.import_utils")
    install("quiet_codecs")
    install("quiet_codecs")  # idempotent: one filter
    (quiet,) = [f for f in log.filters if isinstance(f, _OneLineCodecWarning)]
    quiet.said = False
    warning = ("Could not load libtorchcodec.\nTraceback (most recent call last): ...\n[end of libtorchcodec loading "
               "traceback].\n'torchcodec' is installed but cannot be loaded (see the error above). Falling back to "
               "'pyav' as a default decoder.")  # fmt: skip
    with caplog.at_level(logging.WARNING, logger=log.name):
        log.warning(warning)
        log.warning(warning)
        log.warning("another warning")
    assert [r.getMessage() for r in caplog.records if r.name == log.name] == [CODEC_LINE, "another warning"]


@pytest.mark.parametrize(("cameras", "episodes"), [((), None), ((), [0, 2]), (("front", "wrist"), [1, 2])])
def test_a_dataset_read_from_memory_gives_lerobots_items_and_batches(tmp_path, monkeypatch, cameras, episodes):
    """What the heads and the base train on (latents without images, demos with them): items and seeded DataLoader
    batches equal, bit for bit and dtype for dtype, to LeRobot's own reads."""
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.patches.dataset_query import PreloadedRows, preloaded_get_item

    assert DatasetReader.get_item is preloaded_get_item
    write_toy_dataset(tmp_path / "ds", episodes=3, length=12, cameras=cameras)
    delta = {"action": [i / 10 for i in range(6)], "observation.state": [-0.1, 0.0]}
    if cameras:
        delta["observation.images.front"] = [-0.1, 0.0]  # an image history: the column query's image path
    ds = LeRobotDataset("local/toy", root=tmp_path / "ds", delta_timestamps=delta, episodes=episodes)

    def batches() -> list[dict]:
        loader = torch.utils.data.DataLoader(ds, batch_size=5, shuffle=True, generator=torch.Generator().manual_seed(0))
        return list(loader)

    ours_items, ours_batches = _items(ds, range(len(ds))), batches()
    assert isinstance(ds.reader.__dict__["_rl2_rows"][1], PreloadedRows)  # it was read from memory
    assert ds.reader._meta is ds.meta and ds.reader.__dict__["_rl2_meta"]._meta is ds.meta  # task names: restored
    if episodes is None:
        assert len({item["task"] for item in ours_items}) == 2  # both tasks' names looked up
    monkeypatch.setattr(DatasetReader, "get_item", DatasetReader._lerobot_get_item)
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", DatasetReader._lerobot_query_hf_dataset)
    monkeypatch.setattr(DatasetReader, "_get_query_indices", DatasetReader._lerobot_get_query_indices)
    _assert_same(ours_items, _items(ds, range(len(ds))))
    _assert_same(ours_batches, batches())
    dtypes = {ours_items[0][k].dtype for k in ("index", "frame_index", "timestamp", "action")}
    assert dtypes == {torch.int64, torch.float32}
    if cameras:
        assert ours_items[0]["observation.images.front"].shape == (2, 3, 32, 32)


def test_a_dataset_over_the_memory_limit_is_read_as_lerobot_does(tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.patches import dataset_query

    monkeypatch.setattr(dataset_query, "PRELOAD_MAX_BYTES", 1000)
    write_toy_dataset(tmp_path / "ds", episodes=1, length=4)
    ds = LeRobotDataset("local/toy", root=tmp_path / "ds")
    assert ds[0]["observation.images.front"].shape == (3, 32, 32)
    assert ds.reader.__dict__["_rl2_rows"][1] is None


def test_an_item_read_from_memory_is_a_copy_of_the_preloaded_rows(tmp_path):
    """Every tensor of an item is new memory, on the slice path (a frame, a chunk inside its episode) and the gather
    path (a chunk clamped at the episode's end): a training loop writing into a batch changes no later read."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    write_toy_dataset(tmp_path / "ds", episodes=2, length=8, cameras=("front",))
    delta = {"action": [i / 10 for i in range(4)], "observation.images.front": [0.0]}
    ds = LeRobotDataset("local/toy", root=tmp_path / "ds", delta_timestamps=delta)
    inside, at_end = ds[0], ds[6]  # frame 6 of 8: its chunk repeats the last frame (padded)
    assert at_end["action_is_pad"].tolist() == [False, False, True, True] and not inside["action_is_pad"].any()
    before = [{k: v.clone() for k, v in ds[i].items() if torch.is_tensor(v)} for i in (0, 6)]
    for item in (inside, at_end):
        for value in item.values():
            if torch.is_tensor(value) and value.dtype.is_floating_point:
                value.add_(1.0)
            elif torch.is_tensor(value) and value.dtype == torch.int64:
                value.add_(1)
    for i, old in zip((0, 6), before, strict=True):
        _assert_same([old], [{k: v for k, v in ds[i].items() if torch.is_tensor(v)}])

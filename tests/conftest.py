"""Shared fixtures: tiny offline base VLAs (LeRobot's own classes) built once per test session."""

from __future__ import annotations

import os

# Nothing in the test-suite may reach the Hugging Face Hub.
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import pytest
import torch

from lerobot_rl2.bases.tiny import SUPPORTED_KINDS, make_tiny_base

B = 2
# The slowest files first. scripts/run_tests.sh runs the files on two pytest-xdist workers (--dist=loadfile: a file's
# tests stay on one worker, so its module fixtures are built once) in collection order (--no-loadscope-reorder; by
# default xdist hands out the files with the most tests first): a long file handed out last would be the run's tail.
SLOW_FILES_FIRST = ("test_metaworld.py", "test_pipeline.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's own order is kept
    if os.environ.get("RL2_SLOW") != "1":  # the slow end-to-end runs only on request (CI stays under 30 min)
        skip = pytest.mark.skip(reason="slow end-to-end run: RL2_SLOW=1 bash scripts/run_tests.sh runs it")
        for item in items:
            if "slow" in item.keywords:
                item.add_marker(skip)


@pytest.fixture(scope="session")
def tiny_base_dirs(tmp_path_factory) -> dict[str, Path]:
    """A saved tiny base per kind: {"pi0": dir, "pi05": dir, "smolvla": dir}."""
    root = tmp_path_factory.mktemp("tiny_bases")
    return {kind: make_tiny_base(kind, root / kind, seed=1) for kind in SUPPORTED_KINDS}


def make_batch(batch_size: int = B, task: str = "pick up the red cube and put it in the toolbox", seed: int = 0):
    """A raw observation batch shaped like our sim's (two 32x32 cameras, 7-d state) plus task strings."""
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.front": torch.rand(batch_size, 3, 32, 32, generator=g),
        "observation.images.wrist": torch.rand(batch_size, 3, 32, 32, generator=g),
        "observation.state": torch.randn(batch_size, 7, generator=g),
        "task": [task] * batch_size,
    }


def placeholder_state(length: int = 5):
    """An rl2_state with a combined band that never flags (+inf), for building a compose_adaptive policy whose bands a
    test then sets itself."""
    import numpy as np

    from lerobot_rl2.heads.calibration import RL2State, make_calibration

    return RL2State(detector=make_calibration({"*": {0.1: np.full(length, np.inf)}}, replan_steps=length))

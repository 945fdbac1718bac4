"""A small LeRobotDataset v3 written with LeRobot's own API (used until/alongside the sim's demos)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_toy_dataset(root: Path, repo_id: str = "local/toy", episodes: int = 3, length: int = 12, seed: int = 0,
                      action_dim: int = 7, cameras: tuple[str, ...] = ("front", "wrist")):  # fmt: skip
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    features = {f"observation.images.{c}": {"dtype": "image", "shape": (32, 32, 3),
                                            "names": ["height", "width", "channels"]} for c in cameras}  # fmt: skip
    features["observation.state"] = {"dtype": "float32", "shape": (7,), "names": [f"j{i}" for i in range(7)]}
    features["action"] = {"dtype": "float32", "shape": (action_dim,), "names": [f"a{i}" for i in range(action_dim)]}
    ds = LeRobotDataset.create(repo_id=repo_id, fps=10, root=root, robot_type="piperx", features=features,
                               use_videos=False)  # fmt: skip
    tasks = ["put the red cube in the toolbox", "place the carrot on the plate"]
    for ep in range(episodes):
        state = rng.normal(size=7).astype(np.float32)
        for _t in range(length):
            action = (state + 0.1 * rng.normal(size=7)).astype(np.float32)[:action_dim]
            frame = {f"observation.images.{c}": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for c in cameras}
            frame.update({"observation.state": state, "action": action, "task": tasks[ep % 2]})
            ds.add_frame(frame)
            state = np.pad(action, (0, 7 - action_dim)).astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return ds

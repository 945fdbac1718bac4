"""LeRobot's ``MetaworldEnv`` with metaworld patched for MuJoCo 4 (see :mod:`lerobot_rl2.sim.metaworld`).

A module of its own because importing it imports Meta-World: a process that unpickles one of these envs (an async
``lerobot-eval`` worker) imports this module, and with it the fix.
"""

from typing import Any

import numpy as np
from lerobot.envs.metaworld import MetaworldEnv as _LeRobotMetaworldEnv

from lerobot_rl2.sim.metaworld import patch_metaworld

patch_metaworld()


class MetaworldEnv(_LeRobotMetaworldEnv):
    """LeRobot's Meta-World env. Two differences: it runs on MuJoCo 4, and ``render()`` (``lerobot-eval``'s videos)
    returns the frame of the last observation instead of rendering the same camera of the same state a second time
    (the same pixels, at half the cost of a step: rendering is most of it on a CPU)."""

    _last_frame: np.ndarray | None = None

    def _format_raw_obs(self, raw_obs: np.ndarray) -> Any:
        obs = super()._format_raw_obs(raw_obs)
        self._last_frame = obs["pixels"]
        return obs

    def render(self) -> np.ndarray:
        return super().render() if self._last_frame is None else self._last_frame.copy()

"""Discovery shim: LeRobot imports ``lerobot_policy_*`` distributions by name; the code lives in ``lerobot_rl2``."""

import lerobot_rl2  # noqa: F401  (registers the `rl2` policy type)
from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors  # noqa: F401

"""lerobot_rl2: RL² (adaptive RL latent compositional steering with test-time scaling) as a LeRobot policy.

Importing this package registers the ``rl2`` policy type with LeRobot (``--policy.type=rl2``), the bundled
simulator (``--env.type=piperx``) and the arm driver (``--robot.type=piperx``), and changes nothing else in LeRobot:
:mod:`lerobot_rl2.patches` says what this project changes there, and when it asks for it.
"""

from lerobot_rl2 import patches as _patches
from lerobot_rl2.configuration_rl2 import RL2Config
from lerobot_rl2.modeling_rl2 import RL2Policy
from lerobot_rl2.processor_rl2 import make_rl2_pre_post_processors
from lerobot_rl2.robot import (
    PiperXRobotConfig,  # registers --robot.type=piperx (the driver imports piper-sdk on connect)
)
from lerobot_rl2.sim.configuration_piperx import PiperXEnvConfig  # registers --env.type=piperx

_patches.install(*_patches.requested())  # only what LEROBOT_RL2_PATCHES names; unset: nothing

__all__ = ["PiperXEnvConfig", "PiperXRobotConfig", "RL2Config", "RL2Policy", "make_rl2_pre_post_processors"]
__version__ = "0.1.0"

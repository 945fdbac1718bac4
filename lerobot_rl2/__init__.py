"""lerobot_rl2: RL² (adaptive RL latent compositional steering with test-time scaling) as a LeRobot policy.

Importing this package registers the ``rl2`` policy type with LeRobot (``--policy.type=rl2``), the bundled
simulator (``--env.type=piperx``) and the arm driver (``--robot.type=piperx``), and makes LeRobot's
``--env.type=metaworld`` work on MuJoCo 4 (:mod:`lerobot_rl2.metaworld`). It also answers LeRobot's dataset delta
queries without decoding columns they do not ask for (:mod:`lerobot_rl2.dataset_query`: same tensors, faster).
"""

from .configuration_rl2 import RL2Config
from .dataset_query import install as _install_dataset_query
from .metaworld import install_compat as _install_metaworld_compat
from .modeling_rl2 import RL2Policy
from .processor_rl2 import make_rl2_pre_post_processors
from .robot import PiperXRobotConfig  # registers --robot.type=piperx (the driver imports piper-sdk on connect)
from .sim.configuration_piperx import PiperXEnvConfig  # registers --env.type=piperx

_install_metaworld_compat()
_install_dataset_query()

__all__ = ["PiperXEnvConfig", "PiperXRobotConfig", "RL2Config", "RL2Policy", "make_rl2_pre_post_processors"]
__version__ = "0.1.0"

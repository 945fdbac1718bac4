"""The PiPER-family arm as a LeRobot robot (``--robot.type=piperx``) and its simulated stand-in.

- :mod:`.config_piperx` — ``PiperXRobotConfig`` (``piperx``) and ``PiperXSimCameraConfig`` (``piperx_sim``);
- :mod:`.piperx` — the driver on ``piper-sdk`` (install with ``pip install lerobot_policy_rl2[robot]``);
- :mod:`.leader` — ``PiperXLeaderConfig`` (``piperx_leader``): a PiPER leader arm as teleoperator (and a simulated one);
- :mod:`.safety` — limits, step clamp, non-finite rejection (every command passes it);
- :mod:`.sim_arm` — a MuJoCo-backed PiPER on python-can's virtual bus, and its cameras;
- :mod:`.protocol` — the CAN frames the simulated arm speaks.
"""

from lerobot_rl2.robot.config_piperx import PiperXLeaderConfig, PiperXRobotConfig, PiperXSimCameraConfig
from lerobot_rl2.robot.leader import PiperXLeader, SimulatedPiperLeader
from lerobot_rl2.robot.piperx import PiperXError, PiperXRobot
from lerobot_rl2.robot.safety import ActionLimiter, UnsafeActionError
from lerobot_rl2.robot.sim_arm import PiperXSimCamera, SimulatedPiperArm

__all__ = ["ActionLimiter", "PiperXError", "PiperXLeader", "PiperXLeaderConfig", "PiperXRobot", "PiperXRobotConfig",
           "PiperXSimCamera", "PiperXSimCameraConfig", "SimulatedPiperArm", "SimulatedPiperLeader",
           "UnsafeActionError"]  # fmt: skip

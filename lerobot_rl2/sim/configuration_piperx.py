"""``--env.type=piperx``: LeRobot's env config for the bundled PiperX tabletop simulator."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_rl2.sim import CAMERAS, GYM_ID


@EnvConfig.register_subclass("piperx")
@dataclass
class PiperXEnvConfig(EnvConfig):
    """Tasks: see ``lerobot_rl2.sim.tasks.TASKS``; define your own (OOD variants…) in ``--env.task_file``."""

    task: str = "cube_in_toolbox"
    fps: int = 10
    episode_length: int = 120
    image_size: int = 64
    variant: str = "piper"  # piper | piper_x (joint limits)
    task_file: str | None = None
    # End the episode at the first successful step (LeRobot's convention). false: run the full episode_length
    # (info["is_success"] still every step) - equal-length rollouts for detector calibration.
    terminate_on_success: bool = True
    # frame size of the eval videos (lerobot-eval records its first 10 episodes); = image_size reuses each
    # observation's frame instead of a second render (rl2-pipeline does so: ~4 s per 50-episode run here)
    video_size: int = 256
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            **{f"pixels/{c}": f"{OBS_IMAGES}.{c}" for c in CAMERAS},
        }
    )

    def __post_init__(self) -> None:
        if self.variant not in ("piper", "piper_x"):
            raise ValueError(f"--env.variant must be piper or piper_x, got {self.variant!r}")
        if not self.features:
            self.features = {
                ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,)),
                "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(7,)),
                **{f"pixels/{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3))
                   for c in CAMERAS},
            }  # fmt: skip

    @property
    def package_name(self) -> str:
        return "lerobot_rl2.sim"

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "image_size": self.image_size,
            "variant": self.variant,
            "fps": self.fps,
            "task_file": self.task_file,
            "episode_length": self.episode_length,
            "terminate_on_success": self.terminate_on_success,
            "video_size": self.video_size,
            "max_episode_steps": self.episode_length,  # consumed by gym.make (TimeLimit, _max_episode_steps)
        }

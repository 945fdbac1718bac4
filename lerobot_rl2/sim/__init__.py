"""The bundled PiperX-like tabletop simulator (MuJoCo, primitive geoms, offline).

``--env.type=piperx --env.task=<name>`` in ``lerobot-eval`` / ``lerobot-train``; gymnasium id
``lerobot_rl2/PiperX-v0`` (``gym.make("lerobot_rl2/PiperX-v0", task="cube_in_toolbox")``).
"""

import os

# headless rendering; must be set before mujoco is first imported (osmesa also works: MUJOCO_GL=osmesa)
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym

GYM_ID = "lerobot_rl2/PiperX-v0"
CAMERAS = ("front", "wrist")

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="lerobot_rl2.sim.env:PiperXEnv", max_episode_steps=120)

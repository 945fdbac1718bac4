"""LeRobot's Meta-World suite (``--env.type=metaworld``) for RL²: a mujoco-4 fix and scripted-expert demos.

- :func:`install_compat` (where :mod:`lerobot_rl2.patches` says: the rl2-* commands, ``LEROBOT_RL2_PATCHES``): LeRobot
  0.6.1 pins ``metaworld==3.0.0``, which writes 11 weld parameters into MuJoCo's ``eq_data`` rows; since MuJoCo 4 they
  are ``mujoco.mjNEQDATA`` (12) wide and every Meta-World env fails at reset. The fix writes the same 11 values and
  zeros after them. It is installed lazily, the first time a Meta-World env is created through LeRobot's env config,
  and LeRobot's ``MetaworldEnv`` is swapped for its subclass in :mod:`lerobot_rl2.sim.metaworld_env`, so that the fix
  also
  reaches ``--eval.use_async_envs=true`` workers (they unpickle the env factories and so import that module). Nothing
  else about the env changes.
- :func:`record_demos` (``rl2-make-demos --env=metaworld``): Meta-World's own scripted expert policy for each task,
  run in LeRobot's ``MetaworldEnv`` exactly as ``lerobot-eval`` builds it, recorded into a LeRobotDataset with the
  env's features (``observation.image``, ``observation.state`` = hand xyz + gripper, ``action`` 4-d in [-1, 1]).
  Images are stored at ``--image_size``, resized by the function SmolVLA resizes them with at inference, so a base
  trained on them sees at evaluation the same pixels it was trained on.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_rl2.data.rephrases import load_rephrases, phrasings

FPS = 80  # LeRobot's MetaworldEnv config (episodes are 500 steps; success ends them)
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]
_WELD = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0]  # metaworld 3.0.0's weld parameters


# ------------------------------------------------------------------------------------------- rendering
# render the camera at every k-th step of an episode only (unset: every step); see lerobot_rl2.sim.metaworld_env
RENDER_EVERY = "LEROBOT_RL2_METAWORLD_RENDER_EVERY"


def check_render_every(value: Any, where: str = RENDER_EVERY) -> int:
    """``value`` as a positive int, else a ``ValueError`` naming ``where``."""
    try:
        every = int(value)
    except (TypeError, ValueError):
        every = 0
    if every < 1 or str(value).strip() != str(every):
        raise ValueError(f"{where}={value!r}: give a positive integer, the policy's --policy.n_action_steps (the "
                         "steps between its replans), or 1 (or unset it) to render every step")  # fmt: skip
    return every


def render_every_from_environ() -> int:
    """:data:`RENDER_EVERY` of this process (1 when unset)."""
    value = os.environ.get(RENDER_EVERY, "").strip()
    return check_render_every(value) if value else 1


def check_every_frame_rendered() -> None:
    """Refuse :data:`RENDER_EVERY` > 1 where every step's frame is kept (``--keep_images=true``)."""
    every = render_every_from_environ()
    if every > 1:  # the frames between replans would be stale copies
        raise ValueError(f"--keep_images=true keeps every step's frame, and {RENDER_EVERY}={every} renders every "
                         f"{every}th only: unset {RENDER_EVERY} for this collection")  # fmt: skip


def render_environ(ckpt: Path, env_type: str = "metaworld") -> dict[str, str]:
    """:data:`RENDER_EVERY` for the runs of the rl2 checkpoint ``ckpt`` in an ``env_type`` env: its
    ``n_action_steps`` on Meta-World, nothing elsewhere."""
    import json

    if env_type != "metaworld":
        return {}
    steps = json.loads((Path(ckpt) / "config.json").read_text()).get("n_action_steps")
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"{Path(ckpt) / 'config.json'}: n_action_steps={steps!r}, not the positive number of "
                         "steps between replans that Meta-World's frames are rendered at")  # fmt: skip
    return {RENDER_EVERY: str(steps)}


# ------------------------------------------------------------------------------------------- mujoco-4 fix
def _reset_mocap_welds(self: Any) -> None:
    """metaworld's ``SawyerMocapBase.reset_mocap_welds``, for ``eq_data`` rows of any width ≥ 11."""
    import mujoco

    if self.model.nmocap > 0 and self.model.eq_data is not None:
        row = np.zeros(self.model.eq_data.shape[1])
        row[: len(_WELD)] = _WELD
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i] = row


@functools.cache
def patch_metaworld() -> None:
    """Apply the weld fix to metaworld when this MuJoCo needs it (idempotent)."""
    import mujoco
    from metaworld import sawyer_xyz_env

    if getattr(mujoco, "mjNEQDATA", len(_WELD)) != len(_WELD):
        sawyer_xyz_env.SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds


def install_compat() -> None:
    """Make ``--env.type=metaworld`` work on this MuJoCo: the first ``create_envs`` patches metaworld and has LeRobot
    build :class:`lerobot_rl2.sim.metaworld_env.MetaworldEnv`. Nothing of Meta-World is imported before that."""
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

    original = MetaworldEnvConfig.create_envs
    if getattr(original, "_rl2_compat", False):
        return

    @functools.wraps(original)
    def create_envs(self: Any, n_envs: int, use_async_envs: bool = False) -> Any:
        from lerobot.envs import metaworld as lerobot_metaworld

        from lerobot_rl2.sim.metaworld_env import MetaworldEnv

        lerobot_metaworld.MetaworldEnv = MetaworldEnv
        return original(self, n_envs=n_envs, use_async_envs=use_async_envs)

    create_envs._rl2_compat = True
    MetaworldEnvConfig.create_envs = create_envs


# ---------------------------------------------------------------------------------------------- demos
def demo_features(image_size: int) -> dict[str, dict]:
    """LeRobotDataset features of ``--env.type=metaworld`` (``obs_type=pixels_agent_pos``), image at ``image_size``."""
    from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

    return {
        OBS_IMAGE: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        OBS_STATE: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": STATE_NAMES},
        ACTION: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": ACTION_NAMES},
    }


def resize_frame(frame: np.ndarray, image_size: int) -> np.ndarray:
    """(H, W, 3) uint8 → (image_size, image_size, 3) uint8, by SmolVLA's own ``resize_with_pad``."""
    import torch
    from lerobot.policies.common.vla_utils import resize_with_pad

    img = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1)[None].float() / 255.0
    img = resize_with_pad(img, image_size, image_size, pad_value=0)
    return (img[0].permute(1, 2, 0).clamp(0, 1) * 255.0).round().to(torch.uint8).numpy()


class _RawObs:
    """Keeps the inner Meta-World env's last 39-d state observation (what its scripted expert reads)."""

    def __init__(self, inner: Any):
        self.last: np.ndarray | None = None
        step, reset = inner.step, inner.reset

        def wrapped_step(action: Any, step=step) -> Any:
            out = step(action)
            self.last = out[0]
            return out

        def wrapped_reset(*args: Any, reset=reset, **kwargs: Any) -> Any:
            out = reset(*args, **kwargs)
            self.last = out[0]
            return out

        inner.step, inner.reset = wrapped_step, wrapped_reset


def run_expert_episode(env: Any, seed: int, rng: np.random.Generator, action_noise: float,
                       on_step: Any = None) -> bool:  # fmt: skip
    """One episode of the task's scripted expert in a LeRobot ``MetaworldEnv``; ``on_step(obs, action)`` sees each
    observation with the action taken from it. True when the task succeeded (which ends the episode)."""
    env._ensure_env()
    raw = getattr(env, "_rl2_raw", None) or _RawObs(env._env)
    env._rl2_raw = raw
    obs, _ = env.reset(seed=seed)
    for _ in range(env._max_episode_steps):
        action = np.asarray(env.expert_policy.get_action(raw.last), dtype=np.float32)
        action = np.clip(action + rng.normal(0.0, action_noise, action.shape), -1.0, 1.0).astype(np.float32)
        if on_step is not None:
            on_step(obs, action)
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("is_success"):
            return True
        if terminated or truncated:
            return False
    return False


def record_demos(root: Path, repo_id: str, tasks: list[str], episodes_per_task: int, image_size: int, seed: int,
                 instructions_path: str | None, action_noise: float, max_attempts_factor: int) -> Any:  # fmt: skip
    """Successful scripted-expert episodes of each Meta-World task into a LeRobotDataset (resumes, like the PiperX
    demos). Episode k of a task is recorded with phrasing k mod (1 + n) of its LeRobot instruction."""
    from lerobot.envs.metaworld import TASK_DESCRIPTIONS
    from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

    from lerobot_rl2.data.demos import open_demo_dataset, record_task
    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    unknown = [t for t in tasks if t.removeprefix("metaworld-") not in TASK_DESCRIPTIONS]
    if unknown:
        raise ValueError(f"unknown Meta-World tasks {unknown}; LeRobot's are {sorted(TASK_DESCRIPTIONS)}")
    alternatives = load_rephrases(instructions_path) if instructions_path else {}
    rec, done = open_demo_dataset(root, repo_id, fps=FPS, robot_type="sawyer", features=demo_features(image_size),
                                 use_videos=False)  # fmt: skip
    for ti, task in enumerate(tasks):
        env = MetaworldEnv(task=task, obs_type="pixels_agent_pos", render_every=1)  # every frame is kept

        def attempt(have: int, tries: int, env: Any = env, ti: int = ti) -> list[dict] | None:
            frames: list[dict] = []

            def record(obs: dict, action: np.ndarray) -> None:
                frames.append({OBS_IMAGE: resize_frame(obs["pixels"], image_size),
                               OBS_STATE: np.asarray(obs["agent_pos"], np.float32), ACTION: action})  # fmt: skip

            # disjoint from lerobot-eval's seeds (--seed + episode index) and per task and attempt
            episode_seed = 10_000_000 + seed * 1_000_000 + ti * 10_000 + have * 10 + tries % 10
            ok = run_expert_episode(env, episode_seed, np.random.default_rng(episode_seed), action_noise, record)
            return frames if ok else None

        options = phrasings(alternatives, env.task_description)
        give_up = "Meta-World's expert keeps failing: lower --action_noise"
        record_task(rec, done, task, options, episodes_per_task, attempt, give_up, max_attempts_factor)
        env.close()
    return rec.read()

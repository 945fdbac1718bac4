"""``rl2-make-demos``: record a scripted expert into a LeRobotDataset v3 — ours on PiperX tasks (default), or
Meta-World's own on its tasks in LeRobot's ``--env.type=metaworld`` (``--env=metaworld``, see
:mod:`lerobot_rl2.sim.metaworld`).

Only successful episodes are kept (the expert's noise makes them imperfect, not failed). Images are stored
as video (default) or PNG (``--use_videos=false``); features follow ``--env.type=piperx``:
``observation.images.{front,wrist}``, ``observation.state`` (6 joints + gripper), ``action``, and the task
string. Re-running resumes: episodes already in the dataset are kept and recording continues from there.

    rl2-make-demos --root=data/piperx_demos --tasks='[cube_in_toolbox,carrot_on_plate]' --episodes_per_task=50
    rl2-make-demos --env=metaworld --root=data/mw_demos --tasks='[button-press-v3]' --use_videos=false
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import draccus
import numpy as np

JOINT_NAMES = [f"joint{i + 1}" for i in range(6)] + ["gripper"]


@dataclass
class MakeDemosConfig:
    env: str = "piperx"  # piperx (our sim) | metaworld (LeRobot's Meta-World suite; its experts, its 480² frames)
    root: str = "data/piperx_demos"
    repo_id: str = "local/piperx_demos"
    tasks: list[str] = field(default_factory=lambda: ["cube_in_toolbox", "carrot_on_plate"])
    episodes_per_task: int = 20
    image_size: int = 64
    use_videos: bool = True
    seed: int = 0
    # YAML/JSON {instruction: [phrasings]}: episode k of a task is recorded with phrasing k mod (1 + len), the
    # instruction itself first (language augmentation for the base VLA); None: the instruction only
    instructions_path: str | None = None
    waypoint_noise: float = 0.003  # piperx only
    action_noise: float = 0.005  # Gaussian noise on each expert action (joint targets; Meta-World: in [-1, 1])
    max_attempts_factor: int = 3  # give up on a task after this many attempts per wanted episode

    def __post_init__(self) -> None:
        for name in ("episodes_per_task", "image_size", "max_attempts_factor"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name}={getattr(self, name)}: give a positive number")
        if not self.tasks:
            raise ValueError("--tasks is empty: name the tasks to record, e.g. --tasks='[cube_in_toolbox]'")
        from lerobot_rl2.data.inputs import check_writable

        check_writable(self.root, "--root")


def _features(image_size: int, use_videos: bool) -> dict:
    from lerobot_rl2.sim import CAMERAS

    img = {"dtype": "video" if use_videos else "image", "shape": (image_size, image_size, 3),
           "names": ["height", "width", "channels"]}  # fmt: skip
    feats = {f"observation.images.{c}": dict(img) for c in CAMERAS}
    feats["observation.state"] = {"dtype": "float32", "shape": (7,), "names": JOINT_NAMES}
    feats["action"] = {"dtype": "float32", "shape": (7,), "names": JOINT_NAMES}
    return feats


def run(cfg: MakeDemosConfig):
    if cfg.env == "metaworld":
        if cfg.use_videos:
            raise ValueError("--env=metaworld writes images (PNG) only: pass --use_videos=false")
        from lerobot_rl2.sim.metaworld import record_demos

        return record_demos(Path(cfg.root), cfg.repo_id, cfg.tasks, cfg.episodes_per_task, cfg.image_size, cfg.seed,
                            cfg.instructions_path, cfg.action_noise, cfg.max_attempts_factor)  # fmt: skip
    if cfg.env != "piperx":
        raise ValueError(f"--env={cfg.env!r}: choose piperx or metaworld")
    from lerobot_rl2.data.demos import open_demo_dataset, record_task
    from lerobot_rl2.data.rephrases import load_rephrases, phrasings
    from lerobot_rl2.sim import CAMERAS
    from lerobot_rl2.sim.env import PiperXEnv
    from lerobot_rl2.sim.expert import ExpertConfig, ScriptedExpert, run_episode

    alternatives = load_rephrases(cfg.instructions_path) if cfg.instructions_path else {}
    feats = _features(cfg.image_size, cfg.use_videos)
    rec, done = open_demo_dataset(Path(cfg.root), cfg.repo_id, fps=10, robot_type="piperx", features=feats,
                                 use_videos=cfg.use_videos)  # fmt: skip
    expert = ScriptedExpert(
        ExpertConfig(waypoint_noise=cfg.waypoint_noise, action_noise=cfg.action_noise), seed=cfg.seed
    )
    for ti, task in enumerate(cfg.tasks):
        env = PiperXEnv(task, image_size=cfg.image_size)

        def attempt(have: int, tries: int, env: PiperXEnv = env, ti: int = ti) -> list[dict] | None:
            frames: list[dict] = []

            def record(obs, action, info):
                frame = {f"observation.images.{c}": obs["pixels"][c] for c in CAMERAS}
                frame.update({"observation.state": obs["agent_pos"], "action": np.asarray(action, np.float32)})
                frames.append(frame)

            # seeds are disjoint per task and attempt: re-runs record new, reproducible episodes
            seed = cfg.seed * 1_000_000 + ti * 10_000 + have * 10 + tries % 10
            return frames if run_episode(env, expert, seed, on_step=record) else None

        options = phrasings(alternatives, env.task_description)
        give_up = "the expert keeps failing: check the task definition"
        record_task(rec, done, task, options, cfg.episodes_per_task, attempt, give_up, cfg.max_attempts_factor)
        env.close()
    return rec.read()


def main() -> None:
    ds = run(draccus.parse(MakeDemosConfig))
    print(f"{ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames in {ds.root}")


if __name__ == "__main__":
    main()

"""``rl2-collect-rollouts``: run a policy in a LeRobot env and record rollouts with per-step latents, for
training the failure detector (``rl2-train-detector``). See :mod:`lerobot_rl2.data.rollouts` for the columns.

    rl2-collect-rollouts --policy.path=<base VLA dir / Hub id, or rl2 checkpoint> [--policy.mode=vanilla] \\
        --env.type=piperx --tasks='[cube_in_toolbox,carrot_on_plate]' --episodes_per_seed=100 --seeds='[0,1,2]' \\
        --root=data/rl2_rollouts

A base VLA runs alone (``vanilla``); an rl2 checkpoint runs in its mode (``--policy.mode=...`` to change it).
``--reworded_tasks=told.yaml`` (``{name: {task: <env task>, instruction: <text>}}``) runs the ``--tasks`` entries
named there as their env task told another instruction (LeRobot's Meta-World env fixes its own).
``--keep_images=true`` also records the cameras, so that ``rl2-extract-latents`` can give the rollouts the steering
head's latents at every frame (to train it on the base's own successes and failures beside the demos:
``rl2-merge-latents``); ``--robot_type`` then names the demos' robot type (LeRobot merges one robot type only).
Re-running the same command resumes after the last complete episode.
"""

import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot import envs
from lerobot.configs.policies import PreTrainedConfig


@dataclass
class CollectRolloutsConfig:
    env: envs.EnvConfig
    policy: PreTrainedConfig | None = None  # --policy.path=..., plus --policy.* overrides
    tasks: list[str] = field(default_factory=list)  # env tasks to run (default: --env.task)
    # YAML {name: {task: <env task>, instruction: <text>}}: a --tasks entry named there runs that env task told that
    # instruction (for envs that fix their own, like LeRobot's Meta-World; PiperX takes --env.task_file instead)
    reworded_tasks: str | None = None
    episodes_per_seed: int = 100
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    batch_size: int = 10  # vectorised envs per policy call
    root: str = "data/rl2_rollouts"
    repo_id: str = "local/rl2_rollouts"
    device: str = "cpu"
    keep_images: bool = False  # also record each camera's frames (for rl2-extract-latents)
    like: str | None = None  # root of a dataset (the demos) whose robot type and feature names the rollouts take

    def __post_init__(self) -> None:
        from lerobot_rl2.data.inputs import check_writable
        from lerobot_rl2.scripts.common import policy_path_from_cli, rl2_config_from_path

        for name in ("episodes_per_seed", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name}={getattr(self, name)}: give a positive number")
        if not self.seeds:
            raise ValueError("--seeds is empty: give the collection seeds, e.g. --seeds='[0,1,2]'")
        check_writable(self.root, "--root")

        path, overrides = policy_path_from_cli()
        if not path:
            raise ValueError("give the policy to run: --policy.path=<base VLA or rl2 checkpoint>")
        self.policy = rl2_config_from_path(path, [*overrides, f"--device={self.device}"])
        if not self.tasks:
            task = getattr(self.env, "task", None)
            if not task:
                raise ValueError("give --tasks='[task_a,task_b]' or --env.task=<task>")
            self.tasks = [task]

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def collect(cfg: CollectRolloutsConfig):
    from pathlib import Path

    from lerobot_rl2.data.rephrases import load_reworded_tasks
    from lerobot_rl2.data.rollouts import collect_rollouts
    from lerobot_rl2.scripts.common import load_rl2_policy

    reworded = load_reworded_tasks(cfg.reworded_tasks) if cfg.reworded_tasks else None
    policy = load_rl2_policy(cfg.policy).eval()
    ds = collect_rollouts(policy, cfg.env, cfg.tasks, Path(cfg.root), cfg.episodes_per_seed, cfg.seeds,
                          batch_size=cfg.batch_size, repo_id=cfg.repo_id, reworded=reworded,
                          keep_images=cfg.keep_images, like=cfg.like)  # fmt: skip
    print(f"{ds.meta.total_episodes} rollouts, {ds.meta.total_frames} frames in {ds.root}")
    return ds


def main() -> None:
    from lerobot_rl2.scripts.common import run_cli

    run_cli(CollectRolloutsConfig, collect)


if __name__ == "__main__":
    main()

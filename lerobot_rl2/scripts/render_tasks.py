"""``rl2-render-tasks``: a PNG grid of every PiperX task (rows: front and wrist cameras).

rl2-render-tasks --output=docs/piperx_tasks.png --image_size=160
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import draccus


@dataclass
class RenderTasksConfig:
    output: str = "outputs/piperx_tasks.png"
    image_size: int = 160
    seed: int = 0
    task_file: str | None = None


def main() -> None:
    cfg = draccus.parse(RenderTasksConfig)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lerobot_rl2.sim import CAMERAS
    from lerobot_rl2.sim.env import PiperXEnv
    from lerobot_rl2.sim.tasks import TASKS, load_task_file

    tasks = {**TASKS, **(load_task_file(cfg.task_file) if cfg.task_file else {})}
    fig, axes = plt.subplots(len(CAMERAS), len(tasks), figsize=(1.9 * len(tasks), 2.1 * len(CAMERAS)), squeeze=False)
    for j, (name, spec) in enumerate(tasks.items()):
        env = PiperXEnv(spec, image_size=cfg.image_size)
        env.reset(seed=cfg.seed)
        for i, cam in enumerate(CAMERAS):
            axes[i, j].imshow(env.render_camera(cam))
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
        axes[0, j].set_title(f"{name}\n[{spec.split}]", fontsize=6)
        env.close()
    for i, cam in enumerate(CAMERAS):
        axes[i, 0].set_ylabel(cam, fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(cfg.output)), exist_ok=True)
    fig.savefig(cfg.output, dpi=90)
    print(f"wrote {cfg.output}")


if __name__ == "__main__":
    main()

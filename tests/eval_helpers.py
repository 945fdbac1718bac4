"""Run ``lerobot-eval`` exactly as its console script does, but in this process (saves ~15 s of imports per
run). The argument list is the CLI's: the same parser, plugin loading and ``eval_main`` run."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from unittest import mock


def save_rl2(policy, out: Path) -> Path:
    """Save an RL2Policy + its (pass-through) processors as ``lerobot-eval --policy.path`` expects."""
    from lerobot_rl2 import make_rl2_pre_post_processors

    policy.save_pretrained(out)
    for proc in make_rl2_pre_post_processors(policy.config):
        proc.save_pretrained(out)
    return out


def lerobot_eval(policy_dir: Path, out: Path, *args: str, task: str = "carrot_on_plate", episodes: int = 2,
                 episode_length: int = 12) -> dict:  # fmt: skip
    """``lerobot-eval --policy.path=<policy_dir> --env.type=piperx ... <args>``; returns eval_info.json."""
    from lerobot.scripts import lerobot_eval as cli

    argv = [
        "lerobot-eval", f"--policy.path={policy_dir}", "--env.type=piperx", f"--env.task={task}",
        "--env.image_size=32", f"--env.episode_length={episode_length}", f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={min(episodes, 2)}", "--eval.use_async_envs=false", "--policy.device=cpu",
        f"--output_dir={out}", *args,
    ]  # fmt: skip
    with mock.patch.object(sys, "argv", argv):
        cli.main()
    return json.loads((out / "eval_info.json").read_text())


def run_script(module: str, *args: str) -> None:
    """Run an rl2-* console script (``lerobot_rl2.scripts.<module>:main``) in this process, with its own
    argument parsing."""
    import importlib

    mod = importlib.import_module(f"lerobot_rl2.scripts.{module}")
    with mock.patch.object(sys, "argv", [module, *args]):
        mod.main()

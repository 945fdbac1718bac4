"""The stages that train: ``demos`` (rl2-make-demos), ``base`` (lerobot-train of a tiny SmolVLA), ``latents``
(rl2-extract-latents), ``steering`` (lerobot-train --policy.type=rl2) and ``verifier`` (rl2-train-verifier)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from lerobot_rl2.pipeline.config import DEMOS_REPO
from lerobot_rl2.pipeline.runner import Pipeline

logger = logging.getLogger(__name__)


def demos(pipe: Pipeline) -> None:
    s = pipe.s
    pipe.sh("demos", "rl2-make-demos", f"--env={pipe.cfg.suite_spec.env_type}", f"--root={pipe.demos}",
            f"--repo_id={DEMOS_REPO}",
            f"--tasks=[{','.join(s.in_domain)}]", f"--episodes_per_task={s.demos_per_task}",
            f"--image_size={s.image_size}", "--use_videos=false",
            *([f"--instructions_path={pipe.cfg.instructions_path}"] if pipe.cfg.instructions_path else []),
            )  # fmt: skip


def base(pipe: Pipeline) -> None:
    from lerobot_rl2.bases.tiny import make_tiny_base

    s = pipe.s
    init = pipe.out / "base_init"
    if not (init / "model.safetensors").is_file():
        inputs, outputs = pipe.demo_features()
        make_tiny_base("smolvla", init, input_features=inputs, output_features=outputs, chunk_size=s.chunk_size,
                       seed=0)  # fmt: skip
    train_dir = pipe.out / "base"
    last = train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.is_file():  # interrupted: resume from the last checkpoint
        pipe.sh("base", "lerobot-train", f"--config_path={last}", "--resume=true")
        return
    pipe.sh("base", "lerobot-train", f"--policy.path={init}", f"--dataset.repo_id={DEMOS_REPO}",
            f"--dataset.root={pipe.demos}", f"--steps={s.base_steps}", f"--batch_size={s.base_batch}",
            f"--save_freq={max(1, s.base_steps // 4)}", "--num_workers=0", "--policy.push_to_hub=false",
            f"--policy.optimizer_lr={s.base_lr}", f"--policy.scheduler_warmup_steps={min(100, s.base_steps // 10)}",
            f"--policy.scheduler_decay_steps={s.base_steps}", f"--policy.scheduler_decay_lr={s.base_lr / 100}",
            f"--policy.device={pipe.cfg.device}", f"--output_dir={train_dir}", "--wandb.enable=false",
            "--log_freq=50")  # fmt: skip


def latents(pipe: Pipeline) -> dict[str, Any]:
    """The demos' latents; with ``--steering_data=demos+rollouts`` also the base's own rollouts on the in-domain tasks
    (training-block seeds, kept frames), their latents, and both merged: the steering stage's dataset."""
    s = pipe.s
    pipe.sh("latents", *extract_argv(pipe, DEMOS_REPO, pipe.demos, pipe.out / "latents"))
    if pipe.cfg.steering_data == "demos":
        return {"steering_data": "demos"}
    from lerobot_rl2.data.rollouts import env_seed

    episodes, seeds = s.steering_rollout_episodes, s.steering_rollout_seeds
    for seed in seeds:
        pipe.blocks.require("train", env_seed(seed, 0), episodes, "the steering head's rollouts")
    rollouts = pipe.out / "steering_rollouts"
    pipe.sh("latents", "rl2-collect-rollouts", f"--policy.path={pipe.base_ckpt}", *pipe.env_args(s.in_domain[0]),
            f"--tasks=[{','.join(s.in_domain)}]", f"--episodes_per_seed={episodes}",
            f"--seeds=[{','.join(map(str, seeds))}]", f"--batch_size={s.env_batch}", f"--root={rollouts}",
            "--repo_id=local/rl2_steering_rollouts", "--keep_images=true", f"--like={pipe.demos}",
            f"--device={pipe.cfg.device}")  # fmt: skip
    pipe.sh("latents", *extract_argv(pipe, "local/rl2_steering_rollouts", rollouts, pipe.out / "latents_rollouts"))
    repo_id, mixed = pipe.steering_latents
    pipe.sh("latents", "rl2-merge-latents", f"--inputs=[{pipe.out / 'latents'},{pipe.out / 'latents_rollouts'}]",
            f"--output_dir={mixed}", f"--output_repo_id={repo_id}")  # fmt: skip
    return {"steering_data": pipe.cfg.steering_data}


def extract_argv(pipe: Pipeline, repo_id: str, root: Path, out: Path) -> list[str]:
    """``rl2-extract-latents`` of one dataset with the run's base and horizon, without the cameras."""
    return ["rl2-extract-latents", f"--repo_id={repo_id}", f"--root={root}", f"--base_policy_path={pipe.base_ckpt}",
            f"--output_dir={out}", f"--horizon={pipe.s.steering_horizon}", "--keep_images=false",
            f"--device={pipe.cfg.device}"]  # fmt: skip


def steering(pipe: Pipeline) -> None:
    import shutil

    s = pipe.s
    train_dir = pipe.out / "steering"
    repo_id, root = pipe.steering_latents
    last = train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.is_file():
        train = json.loads(last.read_text())
        made = train["dataset"]
        same_data = made.get("repo_id") == repo_id and Path(made.get("root") or "").name == root.name
        if same_data and train.get("steps") == s.steering_steps:
            pipe.sh("steering", "lerobot-train", f"--config_path={last}", "--resume=true")  # interrupted: resume
            return
        logger.warning("%s trained on %s for %s steps (now %s, %d steps): training it again", train_dir,
                       made.get("root"), train.get("steps"), root, s.steering_steps)  # fmt: skip
        shutil.rmtree(train_dir)
    pipe.sh("steering", "lerobot-train", "--policy.type=rl2", f"--policy.base_policy_path={pipe.base_ckpt}",
            *pipe.head_args(), f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}", f"--steps={s.steering_steps}",
            f"--batch_size={s.steering_batch}", f"--save_freq={max(1, s.steering_steps // 4)}", "--num_workers=0",
            "--policy.push_to_hub=false", f"--policy.device={pipe.cfg.device}", f"--output_dir={train_dir}",
            "--wandb.enable=false", "--log_freq=100")  # fmt: skip


def verifier(pipe: Pipeline) -> dict[str, Any]:
    if pipe.cfg.verifier != "contrastive":
        return {"verifier": pipe.cfg.verifier}
    # the verifier judges the whole executed chunk (the bases here execute all chunk_size actions)
    pipe.sh("verifier", "rl2-train-verifier", f"--dataset_root={pipe.demos}", f"--dataset_repo_id={DEMOS_REPO}",
            f"--policy.path={pipe.steering_ckpt}", *pipe.sampling_args(),
            f"--rephrases_path={pipe.cfg.rephrases_path}", f"--steps={pipe.s.verifier_steps}",
            f"--candidate_frames={pipe.s.verifier_candidate_frames}",
            f"--verifier.chunk={pipe.s.chunk_size}", f"--verifier.camera={pipe.verifier_camera()}",
            f"--output_dir={pipe.out / 'verifier'}",
            f"--device={pipe.cfg.device}")  # fmt: skip
    report = json.loads((pipe.out / "verifier" / "verifier_report.json").read_text())
    keep = ("top1", "chance", "rank_", "n_ranked")
    return {"verifier": "contrastive", **{k: v for k, v in report.items() if k.startswith(keep)}}

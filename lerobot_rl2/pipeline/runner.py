"""The pipeline's runner: the run directory's layout, which stages are done or stale, and the commands the stages
run (each a console script a user would type: ``rl2-*``, ``lerobot-train``, ``lerobot-eval``).

The stages themselves are in :mod:`lerobot_rl2.pipeline.stages`; a stage is complete once
``<output_dir>/<stage>.done.json`` exists, and each stage's commands and output go to ``<output_dir>/logs/<stage>.log``.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tqdm import tqdm

from lerobot_rl2.evidence.seeds import SeedBlocks, seed_blocks
from lerobot_rl2.patches import env_requesting
from lerobot_rl2.pipeline.config import DEMOS_REPO, STAGE_OUTPUTS, STAGES, PipelineConfig
from lerobot_rl2.pipeline.fingerprints import checkpoint_fingerprints, finished_overall
from lerobot_rl2.pipeline.jobs import default_jobs, log_header, run_commands, run_lerobot_evals
from lerobot_rl2.pipeline.provenance import code_version, environment
from lerobot_rl2.sim.metaworld import render_environ

logger = logging.getLogger(__name__)

ALPHA_SKIPPED_NO_ADAPTIVE = "compose_adaptive is not among --modes"
HEAD_LOADING_STAGES = ("verifier", "detector", "alpha", "eval")  # the stages that load an rl2 head, and its base


class Pipeline:
    def __init__(self, cfg: PipelineConfig):
        self.cfg = cfg
        self.s = cfg.sizes
        self.out = Path(cfg.output_dir).resolve()
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.bin = Path(sys.executable).parent
        # the LeRobot commands it runs get the plugin's LeRobot patches too (lerobot_rl2.patches)
        self.env = {**env_requesting(), "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        self.jobs = cfg.jobs or default_jobs()  # runs made at a time (--jobs)
        self.blocks: SeedBlocks = seed_blocks(cfg.suite)

    @property
    def demos(self) -> Path:
        return self.out / "demos"

    @property
    def base_ckpt(self) -> Path:
        return self.out / "base" / "checkpoints" / "last" / "pretrained_model"

    @property
    def steering_ckpt(self) -> Path:
        return self.out / "steering" / "checkpoints" / "last" / "pretrained_model"

    @property
    def steering_latents(self) -> tuple[str, Path]:
        """The repo id and root of the dataset the steering head learns from (the latents stage's output)."""
        if self.cfg.steering_data == "demos":
            return f"{DEMOS_REPO}_rl2_latents", self.out / "latents"
        return f"{DEMOS_REPO}_rl2_latents_mixed", self.out / "latents_mixed"

    @property
    def detector_problem(self) -> str | None:
        """Why no detector could be trained (too few successful rollouts, ...), or None."""
        done = self.done_file("detector")
        return json.loads(done.read_text()).get("detector_problem") if done.is_file() else None

    @property
    def verified_ckpt(self) -> Path:
        """The steering head's checkpoint with the contrastive verifier installed (``--verifier=contrastive``;
        ``critic``: the steering head's own): what every mode's candidates are ranked by, the detector's rollouts
        included."""
        return self.out / "verifier" / "pretrained_model" if self.cfg.verifier == "contrastive" else self.steering_ckpt

    @property
    def detector_ckpt(self) -> Path:
        """The detector stage's rl2 checkpoint, or :attr:`verified_ckpt` alone when no detector could be trained
        (``compose_adaptive`` then is not evaluated, and the report says why)."""
        return self.verified_ckpt if self.detector_problem else self.out / "detector" / "pretrained_model"

    @property
    def final_ckpt(self) -> Path:
        """The checkpoint every mode is evaluated with: the alpha stage's where it wrote one, else the detector's."""
        done = self.done_file("alpha")
        wrote = done.is_file() and json.loads(done.read_text()).get("alpha") is not None and not self.detector_problem
        return self.out / "alpha" / "pretrained_model" if wrote else self.detector_ckpt

    def done_file(self, stage: str) -> Path:
        return self.out / f"{stage}.done.json"

    def eval_dir(self, mode: str, task: str, seed: int) -> Path:
        return self.out / "eval" / mode / task / f"seed{seed}"

    def sh(self, stage: str, *argv: str) -> None:
        """Run one command (a console script of this venv), appending its output to the stage log."""
        self.sh_many(stage, [list(argv)])

    def sh_many(self, stage: str, argvs: list[list[str]], threads: int | None = None,
                environ: dict[str, str] | None = None) -> None:  # fmt: skip
        """Run commands (console scripts of this venv) ``--jobs`` at a time, each with ``threads`` torch threads
        (None: torch's default) and ``environ`` added, output to the stage log (:func:`.jobs.run_commands`)."""
        env = {**self.env, **(environ or {}), **({} if threads is None else {"OMP_NUM_THREADS": str(threads)})}
        argvs = [[str(self.bin / a[0]), *a[1:]] for a in argvs]
        run_commands(argvs, self.jobs, self.out / "logs" / f"{stage}.log", env, f"stage {stage!r}")

    def check_same_scale(self) -> None:
        """Refuse a finished stage of another scale or suite in this dir (naming the ``--scale`` and ``--suite``)."""
        made = recorded_run(self.out)
        if made is not None and (made[1] or self.cfg.scale, made[2]) != (self.cfg.scale, self.cfg.suite):
            done, scale, suite = made
            raise ValueError(f"{self.out} holds a --scale={scale} --suite={suite} run ({done}); this is "
                             f"--scale={self.cfg.scale} --suite={self.cfg.suite}: give --scale={scale} --suite={suite} "
                             "to resume it, or another --output_dir")  # fmt: skip

    def _check_base_located(self) -> None:
        """The rl2 checkpoints of a run dir that was copied or moved still name the base where the run was made
        (LeRobot's configs hold absolute paths), and their modes load it there: say so, and refuse when it is gone.
        The heads of ``--redo`` stages and of the stages after them are left out: they are made again here. Runs
        whose stages load no head (the report alone, or stages before the steering head's) are not checked."""
        if not set(self.cfg.stages) & set(HEAD_LOADING_STAGES):
            return
        heads = {"steering": self.steering_ckpt, "verifier": self.out / "verifier" / "pretrained_model",
                 "detector": self.out / "detector" / "pretrained_model",
                 "alpha": self.out / "alpha" / "pretrained_model"}  # fmt: skip
        first_redo = min((STAGES.index(s) for s in self.cfg.redo), default=len(STAGES))
        elsewhere = []
        for stage, head in heads.items():
            config = head / "config.json"
            named = json.loads(config.read_text()).get("base_policy_path") if config.is_file() else None
            if STAGES.index(stage) >= first_redo or not named or not Path(named).is_absolute():
                continue
            if Path(named).resolve() != self.base_ckpt.resolve():
                elsewhere.append((config, Path(named)))
        gone = [(config, named) for config, named in elsewhere if not named.exists()]
        if gone:
            config, named = gone[0]
            raise FileNotFoundError(
                f"{config} names the base {named}, which is gone: {self.out} was copied or moved from the run dir "
                "that held it. Put that run dir back, or train this one's heads on its own base with "
                "--redo=steering (the stages after it run again)"
            )
        for named in sorted({named for _, named in elsewhere}):
            logger.warning("heads of %s name the base %s, outside it (a copied or moved run dir): their modes load "
                           "that base, so keep it in place", self.out, named)  # fmt: skip

    def run(self) -> Path:
        """Run the stages of ``--stages`` in order; returns where the report is (written by the report stage)."""
        from lerobot_rl2.pipeline.stages import STAGE_RUNNERS

        self.check_same_scale()
        self._check_base_located()
        todo = [s for s in STAGES if s in self.cfg.stages]
        self.check_prerequisites(todo)
        for stage in self.cfg.redo:
            self.clear(stage)
        for stage in (bar := tqdm(todo, desc="rl2-pipeline", unit="stage")):
            bar.set_postfix_str(stage)
            if self.done_file(stage).is_file() and stage != "report" and not self._stale(stage):
                logger.info("stage %s already done", stage)
                continue
            self._invalidate_after(stage)
            t0 = time.time()
            extra = STAGE_RUNNERS[stage](self) or {}
            self.done_file(stage).write_text(json.dumps({"stage": stage, "seconds": round(time.time() - t0, 1),
                                                         "scale_name": self.cfg.scale, "suite": self.cfg.suite,
                                                         "scale": asdict(self.s), "environment": environment(),
                                                         **extra}, indent=2))  # fmt: skip
        return self.out / "results.md"

    def check_prerequisites(self, todo: list[str]) -> None:
        """Refuse, before any work, a stage whose previous stage has neither run in this output dir nor is about to
        (the stages form one chain: each reads what the one before wrote)."""
        for stage in todo:
            i = STAGES.index(stage)
            before = STAGES[i - 1] if i else None
            if before and before not in todo and not self.done_file(before).is_file():
                raise ValueError(f"stage {stage} reads what stage {before} writes, and {before} has not run in "
                                 f"{self.out}: add it to --stages (or leave --stages out to run them all)")  # fmt: skip

    def clear(self, stage: str) -> None:
        """Remove what ``stage`` wrote (:data:`STAGE_OUTPUTS`) and its done file (``--redo``)."""
        import shutil

        for name in STAGE_OUTPUTS[stage]:
            path = self.out / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
        self.done_file(stage).unlink(missing_ok=True)
        logger.info("--redo: stage %s starts from scratch", stage)

    def _invalidate_after(self, stage: str) -> None:
        """A stage that runs makes the later stages' outputs stale: they are no longer marked done (their work
        inside resumes; eval runs of another checkpoint are redone, see :meth:`finished_run`)."""
        for later in STAGES[STAGES.index(stage) + 1 :]:
            if later != "report" and self.done_file(later).is_file():
                logger.info("stage %s runs again: stage %s will too", stage, later)
                self.done_file(later).unlink()

    def ckpt_fingerprint(self, ckpt: Path | None = None, mode: str | None = None) -> str:
        """Identity of a checkpoint (default: the one the modes are evaluated with): its weights and config (less
        where it was loaded from, which LeRobot writes into the config). For a ``mode`` that runs no detector, less
        the detector (its weights, bands, α): its runs stay valid when the detector is retrained or the alpha stage
        picks another α."""
        return checkpoint_fingerprints(ckpt or self.final_ckpt, [mode])[mode]

    def eval_fingerprints(self) -> dict[str, str]:
        """:meth:`ckpt_fingerprint` of the evaluated checkpoint for each mode of the eval stage (weights read once)."""
        return checkpoint_fingerprints(self.final_ckpt, self.eval_modes())

    def finished_run(self, mode: str, task: str, seed: int, fingerprint: str) -> dict[str, Any] | None:
        """The ``overall`` block of a finished eval run of this size, checkpoint and start seed, else None."""
        start = self.blocks.test_start(seed)
        return finished_overall(self.eval_dir(mode, task, seed), fingerprint, start, self.s.eval_episodes)

    def _stale(self, stage: str) -> bool:
        """A finished stage to run again: an eval stage lacking a run of this size, checkpoint and start seed (its
        finished runs are kept); an alpha stage that skipped ``compose_adaptive`` and now has it, or set another
        ``--novelty_alpha``; a detector / latents / steering stage of another ``--adaptive_fallback`` /
        ``--steering_data`` / ``--steering_steps``."""
        if stage == "steering":
            info = json.loads(self.done_file(stage).read_text())
            return info["scale"]["steering_steps"] != self.s.steering_steps
        if stage == "latents":  # made for the other --steering_data
            info = json.loads(self.done_file(stage).read_text())
            return info.get("steering_data", "demos") != self.cfg.steering_data
        if stage == "detector":  # its rollouts ran the other fallback's mode
            info = json.loads(self.done_file(stage).read_text())
            return info.get("adaptive_fallback", "vanilla") != self.cfg.adaptive_fallback
        if stage == "alpha":
            info = json.loads(self.done_file(stage).read_text())
            if info.get("alpha") is None:  # wrote no checkpoint
                if info.get("skipped") == ALPHA_SKIPPED_NO_ADAPTIVE:
                    return "compose_adaptive" in self.cfg.modes
                return "alphas" in info and self.cfg.novelty is not None  # swept nothing; now a test to set
            return info.get("novelty_alpha") != self.cfg.novelty
        if stage != "eval":
            return False
        fingerprints = self.eval_fingerprints()
        return any(not self.finished_run(m, t, k, fingerprints[m]) for m, t, k in self.eval_runs())

    def eval_modes(self) -> list[str]:
        """The modes evaluated: ``compose_adaptive`` needs a calibrated detector."""
        return [m for m in self.cfg.modes if not (m == "compose_adaptive" and self.detector_problem)]

    def eval_runs(self) -> list[tuple[str, str, int]]:
        """(mode, task, seed) of every lerobot-eval run of the eval stage, in run order."""
        s = self.s
        return [(m, t, k) for m in self.eval_modes() for t in s.in_domain + s.ood for k in s.eval_seeds]

    def instruction(self, task: str, task_file: str | None = None) -> str:
        """The instruction the suite's env gives ``task`` (PiperX: from ``task_file`` or the bundled tasks)."""
        if self.cfg.suite_spec.env_type == "metaworld":
            from lerobot.envs.metaworld import TASK_DESCRIPTIONS

            return TASK_DESCRIPTIONS[task.removeprefix("metaworld-")]
        from lerobot_rl2.sim.tasks import get_task

        return get_task(task, task_file).instruction

    def demo_features(self) -> tuple[dict, dict]:
        """The base's input and output features: the demos' (images, state; action)."""
        from lerobot.configs.types import FeatureType
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
        from lerobot.utils.feature_utils import dataset_to_policy_features

        feats = dataset_to_policy_features(LeRobotDatasetMetadata(DEMOS_REPO, root=self.demos).features)
        inputs = {k: f for k, f in feats.items() if f.type is not FeatureType.ACTION}
        return inputs, {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}

    def verifier_camera(self) -> str:
        """The camera the contrastive verifier reads: the demos' front camera (PiperX), else their first image."""
        from lerobot.configs.types import FeatureType

        cams = [k for k, f in self.demo_features()[0].items() if f.type is FeatureType.VISUAL]
        return next((c for c in cams if c.endswith(".front")), cams[0])

    def env_args(self, task: str, rollouts: bool = False, task_file: str | None = None) -> list[str]:
        """``--env.*`` arguments of one task, for lerobot-eval or the detector's ``rollouts`` (from ``task_file``)."""
        s = self.s
        env_type = self.cfg.suite_spec.env_type
        if env_type == "metaworld":  # LeRobot's env: its own frame size and episode length
            return [f"--env.type={env_type}", f"--env.task={task}", "--env.obs_type=pixels_agent_pos"]
        args = [
            f"--env.type={env_type}",
            f"--env.task={task}",
            f"--env.image_size={s.image_size}",
            f"--env.episode_length={s.episode_length}",
            *([f"--env.task_file={task_file}"] if task_file else []),
        ]
        if not rollouts:
            return [*args, f"--env.video_size={s.image_size}"]
        return [*args, "--env.terminate_on_success=false"]

    def sampling_args(self, rephrases_path: str | Path | None = None) -> list[str]:
        s = self.s
        return [f"--policy.rephrases_path={rephrases_path or self.cfg.rephrases_path}",
                f"--policy.sampling.num_prompts={s.num_prompts}",
                f"--policy.sampling.samples_per_prompt={s.samples_per_prompt}"]  # fmt: skip

    def head_args(self) -> list[str]:
        s = self.s
        action_dim = next(iter(self.demo_features()[1].values())).shape[0]  # the head covers the whole action
        return [f"--policy.steering.hidden_dim={s.head_hidden}", f"--policy.steering.num_critics={s.head_critics}",
                f"--policy.steering.horizon={s.steering_horizon}",
                f"--policy.steering.action_dims={action_dim}"]  # fmt: skip

    def eval_argv(self, ckpt: Path, mode: str, task: str, episodes: int, seed: int, out: Path,
                   task_file: str | None = None, rephrases: Path | None = None, extra: tuple[str, ...] = ()
                   ) -> list[str]:  # fmt: skip
        """The ``lerobot-eval`` command of one run (``extra``: more ``--policy.*`` arguments). ``compose_adaptive``
        runs write their telemetry to ``<out>/telemetry``: the episode records take the first flagged step from it."""
        if mode == "compose_adaptive":
            extra = (*extra, f"--policy.telemetry_dir={out / 'telemetry'}")
        return ["lerobot-eval", f"--policy.path={ckpt}", f"--policy.mode={mode}", *extra,
                *self.sampling_args(rephrases), f"--policy.device={self.cfg.device}",
                *self.env_args(task, task_file=task_file), f"--eval.n_episodes={episodes}",
                f"--eval.batch_size={min(episodes, self.s.env_batch)}", "--eval.use_async_envs=false",
                f"--seed={seed}", f"--output_dir={out}"]  # fmt: skip

    def rollouts_argv(self, tasks: list[str], task_file: str | None, episodes: int, seeds: list[int],
                       root: Path, reworded: Path | None = None, env_task: str | None = None,
                       rephrases: Path | None = None) -> list[str]:  # fmt: skip
        """The command collecting the rollouts the detector learns from on ``tasks``, with latents: the policy in the
        mode ``compose_adaptive`` runs unflagged (``--adaptive_fallback``: the base alone, or ``rephrase``)
        (``reworded``: an ``rl2-collect-rollouts --reworded_tasks`` file naming ``tasks``, all of them the env task
        ``env_task``; ``rephrases``: another ``--policy.rephrases_path``)."""
        env = self.env_args(env_task or tasks[0], rollouts=True, task_file=task_file)
        return ["rl2-collect-rollouts", *([f"--reworded_tasks={reworded}"] if reworded else []),
                f"--policy.path={self.verified_ckpt}", f"--policy.mode={self.cfg.adaptive_fallback}",
                *self.sampling_args(rephrases), *env, f"--tasks=[{','.join(tasks)}]",
                f"--episodes_per_seed={episodes}",
                f"--seeds=[{','.join(map(str, seeds))}]", f"--batch_size={self.s.env_batch}", f"--root={root}",
                f"--device={self.cfg.device}"]  # fmt: skip

    def evaluate_runs(self, stage: str, runs: list[tuple[list[str], Path, int, str]], ckpt: Path, block: str) -> None:
        """Run ``lerobot-eval`` (argv, output dir, start seed, checkpoint fingerprint) for ``ckpt``, ``--jobs`` at a
        time; each finished run records the checkpoint and start seed it was made from (:func:`finished_overall`). Every
        run's seeds must lie in the seed ``block`` (validation for a selection stage, test for the eval stage)."""
        import shutil

        for argv, out, seed, _ in runs:
            episodes = int(next(a for a in argv if a.startswith("--eval.n_episodes=")).split("=", 1)[1])
            self.blocks.require(block, seed, episodes, f"stage {stage}: the run in {out}")
        log = self.out / "logs" / f"{stage}.log"
        with log.open("a") as f:
            for argv, out, _, _ in runs:
                # interrupted, another size or checkpoint: lerobot-eval refuses an existing output dir
                shutil.rmtree(out, ignore_errors=True)
                f.write(log_header(argv, "queued"))  # their outputs follow as workers run them
        environ = render_environ(ckpt, self.cfg.suite_spec.env_type)
        for i in run_lerobot_evals([r[0] for r in runs], self.jobs, log, f"lerobot-eval ({stage})", environ):
            _, out, seed, fingerprint = runs[i]
            (out / "rl2_checkpoint.json").write_text(json.dumps({"path": str(ckpt), "fingerprint": fingerprint,
                                                                 "start_seed": seed}))  # fmt: skip

    def write_run_info(self) -> dict[str, Any]:
        """``run.json``: what the run chose before its test eval (verifier, α and the validation runs behind it,
        modes left out and why) and its command; ``rl2-report`` shows it beside the numbers."""
        done = self.done_file("alpha")
        sweep = json.loads(done.read_text()) if done.is_file() else {}
        novelty = json.loads((self.final_ckpt / "config.json").read_text()).get("detector", {}).get("novelty_alpha")
        keys = (
            "alpha",
            "task_alphas",
            "unseen_alpha",
            "chosen",
            "ranked",
            "success",
            "steering_beats_base",
            "seed",
            "unswept",
        )
        info = {"suite": self.cfg.suite, "suite_title": self.cfg.suite_spec.title, "scale": self.cfg.scale,
                "command": self.cfg.command(), "code": code_version(), "environment": environment(),
                "verifier": self.cfg.verifier,
                "adaptive_fallback": self.cfg.adaptive_fallback, "steering_data": self.cfg.steering_data,
                **({"novelty_alpha": novelty} if novelty is not None else {}),
                "alpha": {k: sweep[k] for k in keys if k in sweep},
                "seed_blocks": {name: list(getattr(self.blocks, name)) for name in ("train", "validation", "test")},
                "eval_seeds": list(self.s.eval_seeds), "episodes_per_seed": self.s.eval_episodes,
                "not_evaluated": {m: f"no failure detector: {self.detector_problem}"
                                  for m in self.cfg.modes if m not in self.eval_modes()}}  # fmt: skip
        (self.out / "run.json").write_text(json.dumps(info, indent=2) + "\n")
        return info


def recorded_run(out: Path) -> tuple[str, str | None, str] | None:
    """The first done file in the run dir ``out`` with the scale (None in old ones) and suite it ran at, or None."""
    for stage in STAGES:
        done = Path(out) / f"{stage}.done.json"
        if done.is_file():
            info = json.loads(done.read_text())
            return done.name, info.get("scale_name"), info.get("suite", "piperx")
    return None

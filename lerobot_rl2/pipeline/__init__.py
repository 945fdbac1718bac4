"""``rl2-pipeline``: the whole RL² chain on the bundled sim, offline, resumable, stage by stage.

``--suite=piperx`` (default) runs it on our PiperX sim (OOD = unseen prompts of the trained tasks);
``--suite=metaworld`` on LeRobot's ``--env.type=metaworld`` with Meta-World's own scripted experts (OOD = held-out
tasks of the trained family: see :data:`SUITES`).

Stages (each skips work already done and can be run alone with ``--stages='[name,...]'``):

1. ``demos``    — scripted-expert demonstrations of the in-domain tasks (``rl2-make-demos``);
2. ``base``     — a small base VLA (LeRobot's SmolVLA class at a tiny size, images in the input) trained on them with
   ``lerobot-train`` (resumed from its last checkpoint when interrupted);
3. ``latents``  — the base's action-expert latents and chunked-TD targets (``rl2-extract-latents``);
4. ``steering`` — the steering head (``lerobot-train --policy.type=rl2``);
5. ``verifier`` — the CoVer-style contrastive verifier trained on the demos and on the steering checkpoint's own
   candidates at every demo frame, ranked by distance to the demo chunk (``rl2-train-verifier
   --candidate_frames``), and installed in that checkpoint (``--verifier=critic`` skips it and ranks candidates by
   the steering head's critic);
6. ``detector`` — rollouts of that checkpoint in the mode ``compose_adaptive`` runs where the detector does not flag
   (``--adaptive_fallback``: ``vanilla``, the base alone, or ``rephrase``, Algorithm 1's else-branch with the
   verifier; ``rl2-collect-rollouts``): the detector predicts the failures of what would run unflagged, and its
   band is calibrated on its successes, under the in-domain instructions, their test-time rephrases and unseen
   wordings of them (``rl2:detector_wordings_piperx.yaml``: failures the wording predicts from step 0;
   Meta-World: ``rl2:detector_wordings_metaworld.yaml``, told to LeRobot's env by ``rl2-collect-rollouts
   --reworded_tasks``), and, where OOD means held-out tasks (Meta-World), on other tasks of the suite that are never
   trained nor evaluated on (failures the scene predicts: :attr:`Scale.detector_other_tasks`); then the SAFE
   detector and its conformal bands (``rl2-train-detector``), giving the rl2 checkpoint with every head;
7. ``alpha``    — the paper's α heuristic, second half (:meth:`Pipeline.alpha_groups`): per in-domain task, its own
   band's top-3 α by balanced accuracy each run ``compose_adaptive`` on that task; the combined band's on unseen
   wordings held out from the detector too (``rl2:alpha_sweep_wordings_piperx.yaml``; never the evaluated OOD
   prompts); from the validation seed block; the best ones are written into the final checkpoint
   (``alpha/pretrained_model``);
8. ``eval``     — ``lerobot-eval`` for every mode x task x seed (``--jobs`` at a time, in worker processes that
   import LeRobot once: :mod:`lerobot_rl2.pipeline.jobs`; seed k resets from its own part of the test seed block,
   :func:`eval_start_seed`), after the run's choices are written to ``run.json``;
9. ``report``   — the episode records ``episodes.jsonl`` and, from them alone, ``rl2-report``'s ``results.md`` /
   ``results.json`` / ``results.png`` (:mod:`lerobot_rl2.evidence.report`).

Seeds come in three blocks, defined once in the suite's table (:mod:`lerobot_rl2.evidence.seeds`): demos and
rollouts use the training block, the alpha stage (every choice) the validation block, the eval stage the test block;
a run outside its stage's block is refused.

Every external step is the command a user would type; each stage's commands and output go to
``<output_dir>/logs/<stage>.log`` and a stage is complete once ``<output_dir>/<stage>.done.json`` exists.
``--redo='[stage,...]'`` runs stages again from scratch (their outputs are removed first).
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from lerobot_rl2.configs import bundled
from lerobot_rl2.configuration_rl2 import ADAPTIVE_FALLBACKS
from lerobot_rl2.evidence.seeds import SeedBlocks, seed_blocks
from lerobot_rl2.heads.calibration import STATE_FILE, RL2State
from lerobot_rl2.patches import env_requesting
from lerobot_rl2.pipeline.jobs import RUN_THREADS, default_jobs, run_lerobot_evals

logger = logging.getLogger(__name__)

# the detector's rollouts under other wordings of its tasks' instructions: their task files
DETECTOR_VARIANT_TASKS = {
    "rephrased": "detector_rephrased_tasks.yaml",
    "unseen_wordings": "detector_wording_tasks.yaml",
}
DETECTOR_REPHRASES = "detector_rephrases.yaml"  # rephrase mode: rephrases of the reworded instructions
DETECTOR_OTHER_TASKS = "rollouts_other_tasks"  # the detector's rollouts on tasks never trained nor evaluated on
DETECTOR_WEIGHTS = ("detector.",)  # the rl2 state dict's detector entries
STAGES = ("demos", "base", "latents", "steering", "verifier", "detector", "alpha", "eval", "report")
# what each stage writes under the output dir: ``--redo`` removes it before the stage runs again
STAGE_OUTPUTS = {"demos": ["demos"], "base": ["base_init", "base"], "latents": ["latents", "latents.parts"],
                 "steering": ["steering"],
                 "detector": ["rollouts", *(f"rollouts_{name}" for name in DETECTOR_VARIANT_TASKS),
                              *DETECTOR_VARIANT_TASKS.values(), DETECTOR_REPHRASES, DETECTOR_OTHER_TASKS,
                              "detector"],
                 "verifier": ["verifier"], "alpha": ["alpha"], "eval": ["eval"],
                 "report": ["episodes.jsonl", "stages.json", "results.md", "results.json",
                            "results.png"]}  # fmt: skip
VERIFIERS = ("contrastive", "critic")
REPO_ROOT = Path(__file__).resolve().parents[2]  # a clone's root (its git commit is recorded in run.json)
DEFAULT_REPHRASES = bundled("rephrases_piperx.yaml")
DEFAULT_INSTRUCTIONS = bundled("instructions_piperx_train.yaml")  # the demos' language augmentation
DEFAULT_DETECTOR_WORDINGS = bundled("detector_wordings_piperx.yaml")  # unseen wordings, detector rollouts only
DEFAULT_ALPHA_WORDINGS = bundled("alpha_sweep_wordings_piperx.yaml")  # unseen by the detector too: the alpha stage
DEMOS_REPO = "local/rl2_pipeline_demos"
ALPHA_SWEEP_REFERENCE_MODES = ("vanilla", "compose_always")  # the base alone, the steering alone: the tie-break
ALPHA_SKIPPED_NO_ADAPTIVE = "compose_adaptive is not among --modes"
COMBINED_GROUP = "combined"  # the alpha stage's instructions without a band of their own: they share one α


def eval_start_seed(seed: int, suite: str = "piperx") -> int:
    """lerobot-eval's ``--seed`` for the pipeline's eval seed ``seed`` (lerobot-eval resets episode i with
    ``--seed`` + i): its part of the suite's test seed block."""
    return seed_blocks(suite).test_start(seed)


@dataclass
class Scale:
    """Sizes of one run. ``smoke``: CI (minutes); ``small``: the default, for 2 CPU cores; ``paper``: for a GPU."""

    demos_per_task: int
    image_size: int
    base_steps: int
    base_batch: int
    base_lr: float  # peak; cosine decay to 1 % of it over base_steps after a short warm-up
    chunk_size: int
    steering_steps: int
    steering_batch: int
    head_hidden: int
    head_critics: int
    verifier_steps: int  # rl2-train-verifier (the contrastive verifier)
    # demo frames at which the base's own P x S candidates are sampled and ranked by distance to the demo chunk
    # (rl2-train-verifier --candidate_frames): without them the verifier never learns to tell base samples apart
    verifier_candidate_frames: int
    rollout_episodes: int  # per seed and task
    rollout_seeds: list[int]
    detector_epochs: int
    detector_grid_seeds: list[int]
    detector_lambda_regs: list[float]  # the grid's λ_reg values (rl2-train-detector --grid.lambda_regs)
    eval_episodes: int
    eval_seeds: list[int]
    episode_length: int
    num_prompts: int
    samples_per_prompt: int
    in_domain: list[str]
    ood: list[str]
    detector_task_file: str | None = None  # rollout tasks for the detector (default: the in-domain tasks)
    # episodes per rephrase of each detector task's instruction (the --rephrases_path table the deployment samples
    # prompts from; the OOD prompts stay unseen), one seed: the detector learns that wording alone is no failure
    # signal and the combined band (the OOD tasks') is calibrated on successes under varied prompts. 0: none
    detector_rephrase_episodes: int = 0
    # episodes per *unseen* wording of each detector task's instruction (the suite's detector wordings: never
    # trained on, never evaluated), one more seed: the base fails under most of them from the first steps, so the
    # detector learns what a failure that the wording alone predicts looks like at step 0. 0: none
    detector_wording_episodes: int = 0
    # env tasks the base is never trained nor evaluated on, under their own instructions, episodes each (one more
    # seed): failures that the *scene* predicts, as the OOD tasks' are where OOD means held-out tasks (Meta-World:
    # other tasks of the benchmark, a wall in one of them); the wordings' failures are the base's own scenes. 0: none
    detector_other_tasks: list[str] = field(default_factory=list)
    detector_other_episodes: int = 0
    # the paper's α heuristic, second half: the detector's top-k α by balanced accuracy are each run in
    # compose_adaptive and the one with the best success wins (the alpha stage). Episodes per in-domain task and per
    # unseen wording (the suite's alpha wordings: not the detector's, never the evaluated OOD prompts); 0 / 0: keep
    # the balanced-accuracy pick
    alpha_sweep_episodes: int = 0
    alpha_sweep_wording_episodes: int = 0
    # α is chosen by balanced accuracy counting a failure as detected only when flagged in the first half of the
    # episode (rl2-train-detector --detect_by): flagged anywhere, the surest, latest band wins, too late to steer
    detector_detect_by: float = 0.5
    # envs stepped together in evals and rollouts (one policy call each step). A vector env steps its finished envs
    # until the last one is done, so where a step is dear (Meta-World's 480² renders) 1 is cheaper: each episode
    # then costs its own length, not the longest of its batch
    env_batch: int = 10


SCALES = {
    "smoke": Scale(demos_per_task=7, image_size=32,
                   base_steps=4, base_batch=4, base_lr=1e-3, chunk_size=10,
                   steering_steps=4, steering_batch=8, head_hidden=32, head_critics=2, verifier_steps=10,
                   verifier_candidate_frames=16,
                   rollout_episodes=12, rollout_seeds=[0], detector_epochs=5, detector_grid_seeds=[0],
                   detector_lambda_regs=[1e-3, 1e-2],
                   eval_episodes=1, eval_seeds=[0], episode_length=20, num_prompts=2, samples_per_prompt=2,
                   in_domain=["cube_in_toolbox", "carrot_on_plate"], ood=["cube_in_toolbox_ood_prompt"],
                   detector_task_file=str(bundled("piperx_detector_smoke_tasks.yaml")),
                   detector_rephrase_episodes=1, detector_wording_episodes=1, alpha_sweep_episodes=1,
                   alpha_sweep_wording_episodes=1),
    # small: sized for 2 CPU cores from measured costs — base ~2.7 steps/s at batch 32, 64 px (data-bound: LeRobot
    # decodes both cameras of every queried row); lr 1e-3 (SmolVLA's 1e-4 is for fine-tuning: this base starts
    # from random weights). The latents are written without images, so the steering head trains at ~2 steps/s at
    # batch 128; env ~6.5 ms/step with both cameras. The detector grid keeps λ_reg 1e-3 / 1e-2: in two runs its nine
    # best of 24 configs all had one of them (0.1 and 1.0 topped at val AUC 0.78 / 0.72 vs 0.99 / 0.90)
    "small": Scale(demos_per_task=50, image_size=64,
                   base_steps=2000, base_batch=32, base_lr=1e-3, chunk_size=10,
                   steering_steps=1000, steering_batch=128, head_hidden=256, head_critics=4, verifier_steps=600,
                   verifier_candidate_frames=4000,
                   rollout_episodes=20, rollout_seeds=[0, 1], detector_epochs=100, detector_grid_seeds=[0],
                   detector_lambda_regs=[1e-3, 1e-2],
                   # eval seeds 0-2 are spent: choices were made after their results were seen (docs/results/)
                   eval_episodes=20, eval_seeds=[3, 4, 5], episode_length=80, num_prompts=4, samples_per_prompt=3,
                   in_domain=["cube_in_toolbox", "carrot_on_plate"],
                   ood=["cube_in_toolbox_ood_prompt", "carrot_on_plate_ood_prompt"], detector_rephrase_episodes=10,
                   detector_wording_episodes=10, alpha_sweep_episodes=10, alpha_sweep_wording_episodes=5),
    "paper": Scale(demos_per_task=200, image_size=224,
                   base_steps=30000, base_batch=32, base_lr=1e-4, chunk_size=50,
                   steering_steps=100000, steering_batch=256, head_hidden=512, head_critics=10, verifier_steps=20000,
                   verifier_candidate_frames=20000,
                   rollout_episodes=100, rollout_seeds=[0, 1, 2], detector_epochs=300, detector_grid_seeds=[0, 1, 2],
                   detector_lambda_regs=[1e-3, 1e-2, 1e-1, 1.0],
                   eval_episodes=50, eval_seeds=[0, 1, 2], episode_length=120, num_prompts=8, samples_per_prompt=5,
                   in_domain=["cube_in_toolbox", "carrot_on_plate"],
                   ood=["cube_in_toolbox_ood_prompt", "carrot_on_plate_ood_prompt"], detector_rephrase_episodes=25,
                   detector_wording_episodes=25, alpha_sweep_episodes=50, alpha_sweep_wording_episodes=10),
}  # fmt: skip
MODES = ["vanilla", "repeated", "rephrase", "compose_always", "compose_adaptive"]


@dataclass(frozen=True)
class Suite:
    """What a run is made on: a LeRobot env type, its language tables, and what it changes in each scale."""

    env_type: str
    title: str  # for the report
    rephrases: Path  # test-time rephrases of every task's instruction (--policy.rephrases_path)
    instructions: Path  # training-time phrasings of the in-domain instructions (the demos' language augmentation)
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)  # scale name → Scale fields
    # unseen wordings of the in-domain instructions for the detector's rollouts (Scale.detector_wording_episodes)
    detector_wordings: Path | None = None
    # more of them, held out from the detector too, for the alpha stage (Scale.alpha_sweep_wording_episodes)
    alpha_wordings: Path | None = None


_BUTTONS = (["button-press-v3", "button-press-topdown-v3"], ["button-press-wall-v3", "button-press-topdown-wall-v3"])
# Meta-World: LeRobot's env fixes 500-step episodes (success ends one) and 480² frames (~0.1 s a step on 2 CPU cores
# with software rendering, so a failed episode costs ~1 min); the OOD tasks are held-out members of the trained family
# (a wall in the way). The base rarely fails in-domain, so the detector's failures come from its rollouts under unseen
# wordings (two episodes each, so that validation holds some too: most fail, at ~1 min apiece); no alpha sweep (its
# wording runs would cost hours). Those failures are of scenes the base knows, and a detector trained on them alone
# fired too late on the wall tasks (the README's Meta-World run), so the detector also sees the base fail on other
# Meta-World tasks, scenes it does not know: a button on a coffee machine, a handle, a wall before a goal (never
# trained nor evaluated on)
_MW = {"episode_length": 500, "detector_task_file": None, "detector_rephrase_episodes": 1,
       "detector_wording_episodes": 2, "alpha_sweep_episodes": 0, "alpha_sweep_wording_episodes": 0,
       "env_batch": 1, "detector_other_tasks": ["coffee-button-v3", "handle-press-v3", "reach-wall-v3"],
       "detector_other_episodes": 4}  # fmt: skip
SUITES = {
    "piperx": Suite("piperx", "the PiperX sim", DEFAULT_REPHRASES, DEFAULT_INSTRUCTIONS,
                    detector_wordings=DEFAULT_DETECTOR_WORDINGS, alpha_wordings=DEFAULT_ALPHA_WORDINGS),
    "metaworld": Suite("metaworld", "Meta-World (button-press family)", bundled("rephrases_metaworld.yaml"),
                       bundled("instructions_metaworld_train.yaml"),
                       detector_wordings=bundled("detector_wordings_metaworld.yaml"), overrides={
                           "smoke": {**_MW, "in_domain": _BUTTONS[0], "ood": _BUTTONS[1][:1], "rollout_episodes": 1,
                                     "detector_rephrase_episodes": 0, "detector_wording_episodes": 0,
                                     "detector_other_episodes": 0},
                           # sized so that a run ends within a few hours on 2 CPU cores: most of it is rendering
                           "small": {**_MW, "in_domain": _BUTTONS[0], "ood": _BUTTONS[1], "demos_per_task": 30,
                                     # eval seeds 0-1 are spent (docs/results/README.md)
                                     "rollout_episodes": 10, "eval_episodes": 10, "eval_seeds": [2]},
                           "paper": {**_MW, "in_domain": _BUTTONS[0], "ood": _BUTTONS[1]}}),
}  # fmt: skip


@dataclass
class PipelineConfig:
    output_dir: str = "outputs/rl2_pipeline"
    scale: str = "small"  # smoke | small | paper
    suite: str = "piperx"  # piperx (our sim) | metaworld (LeRobot's --env.type=metaworld): see SUITES
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    modes: list[str] = field(default_factory=lambda: list(MODES))
    rephrases_path: str | None = None  # default: the suite's
    # phrasings the demos are recorded with; default: the suite's; "none": each task's instruction only
    instructions_path: str | None = None
    # unseen wordings for the detector's rollouts (see Scale.detector_wording_episodes); default: the suite's;
    # "none": no such rollouts
    detector_wordings_path: str | None = None
    # unseen wordings for the alpha stage (see Scale.alpha_sweep_wording_episodes); default: the suite's; "none": none
    alpha_wordings_path: str | None = None
    # which verifier scores the candidates: contrastive (CoVer-style, trained on the demos: the paper's) or critic
    # (the steering head's Q; trained on expert data only it cannot tell good actions from bad ones)
    verifier: str = "contrastive"
    # what compose_adaptive runs where the detector does not flag (--policy.sampling.adaptive_fallback): "rephrase"
    # (Algorithm 1's else-branch: P x S plain candidates, the verifier picks) or "vanilla" (the base's own sample).
    # The detector's rollouts are collected in that mode, so it predicts the failures of what runs unflagged
    adaptive_fallback: str = "vanilla"
    device: str = "cpu"
    eval_episodes: int | None = None  # episodes per seed and task, overriding the scale's (e.g. 50 for the result)
    # lerobot-eval runs (eval, alpha stages) and rollout collections (detector stage) made at a time, in processes
    # of their own; default: one per CPU core, at most 4 (an evaluation on CPU keeps about one core busy). 1: one
    # after another (lerobot-eval in this process). A run's result does not depend on it
    jobs: int | None = None
    # stages to run again from scratch, e.g. after a code change: their outputs are removed first (STAGE_OUTPUTS)
    # and the later stages then run again too (finished eval runs of the same checkpoint are still kept)
    redo: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.jobs is not None and self.jobs < 1:
            raise ValueError(f"--jobs={self.jobs}: give at least 1 (runs made at a time)")
        if self.eval_episodes is not None and self.eval_episodes < 1:
            raise ValueError(f"--eval_episodes={self.eval_episodes}: give a positive number of episodes")
        if self.scale not in SCALES:
            raise ValueError(f"--scale={self.scale!r}: choose one of {sorted(SCALES)}")
        if self.suite not in SUITES:
            raise ValueError(f"--suite={self.suite!r}: choose one of {sorted(SUITES)}")
        self.rephrases_path = self.rephrases_path or str(SUITES[self.suite].rephrases)
        if self.instructions_path == "none":  # no language augmentation
            self.instructions_path = ""
        elif not self.instructions_path:
            self.instructions_path = str(SUITES[self.suite].instructions)
        for name in ("detector_wordings", "alpha_wordings"):
            value = getattr(self, f"{name}_path")
            default = getattr(self.suite_spec, name)
            setattr(self, f"{name}_path", "" if value == "none" else value or str(default or ""))
        if self.verifier not in VERIFIERS:
            raise ValueError(f"--verifier={self.verifier!r}: choose one of {list(VERIFIERS)}")
        if self.adaptive_fallback not in ADAPTIVE_FALLBACKS:
            raise ValueError(f"--adaptive_fallback={self.adaptive_fallback!r}: choose one of "
                             f"{list(ADAPTIVE_FALLBACKS)}")  # fmt: skip
        bad = [s for s in [*self.stages, *self.redo] if s not in STAGES]
        if bad:
            raise ValueError(f"unknown --stages / --redo {bad}; stages are {list(STAGES)}")
        left_out = [s for s in self.redo if s not in self.stages]
        if left_out:
            raise ValueError(f"--redo={left_out} names stages that --stages={self.stages} leaves out; add them there")
        from lerobot_rl2.data.inputs import check_writable

        check_writable(self.output_dir, "--output_dir")

    @property
    def suite_spec(self) -> Suite:
        return SUITES[self.suite]

    @property
    def sizes(self) -> Scale:
        s = replace(SCALES[self.scale], **self.suite_spec.overrides.get(self.scale, {}))
        return s if self.eval_episodes is None else replace(s, eval_episodes=self.eval_episodes)

    def command(self) -> str:
        """The rl2-pipeline command line of this run (for the report)."""
        extra = "" if self.suite == "piperx" else f" --suite={self.suite}"
        extra += "" if self.eval_episodes is None else f" --eval_episodes={self.eval_episodes}"
        extra += "" if self.verifier == "contrastive" else f" --verifier={self.verifier}"
        default_fallback = PipelineConfig.__dataclass_fields__["adaptive_fallback"].default
        extra += "" if self.adaptive_fallback == default_fallback else f" --adaptive_fallback={self.adaptive_fallback}"
        return f"rl2-pipeline --scale={self.scale}{extra} --output_dir={self.output_dir}"


class Pipeline:
    def __init__(self, cfg: PipelineConfig):
        self.cfg = cfg
        self.s = cfg.sizes
        self.out = Path(cfg.output_dir).resolve()
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.bin = Path(sys.executable).parent
        # the LeRobot commands it runs (the base's lerobot-train, lerobot-eval on Meta-World) get the plugin's
        # LeRobot patches too (lerobot_rl2.patches: the same tensors, faster; Meta-World on MuJoCo 4)
        self.env = {**env_requesting(), "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        self.jobs = cfg.jobs or default_jobs()  # runs made at a time (--jobs)
        self.blocks: SeedBlocks = seed_blocks(cfg.suite)

    # ---------------------------------------------------------------------------------- paths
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
        """The rl2 checkpoint every mode is evaluated with: :attr:`detector_ckpt`, set to the alpha stage's α when
        that stage swept some."""
        done = self.done_file("alpha")
        swept = done.is_file() and json.loads(done.read_text()).get("alpha") is not None and not self.detector_problem
        return self.out / "alpha" / "pretrained_model" if swept else self.detector_ckpt

    def done_file(self, stage: str) -> Path:
        return self.out / f"{stage}.done.json"

    # ----------------------------------------------------------------------------------- running
    def sh(self, stage: str, *argv: str) -> None:
        """Run one command (a console script of this venv), appending its output to the stage log."""
        self.sh_many(stage, [list(argv)])

    def sh_many(self, stage: str, argvs: list[list[str]], threads: int | None = None) -> None:
        """Run commands (console scripts of this venv) ``--jobs`` at a time, each with ``threads`` torch threads
        (None: torch's default); their outputs are appended to the stage log command by command, in the order
        given."""
        from concurrent.futures import ThreadPoolExecutor

        log = self.out / "logs" / f"{stage}.log"
        jobs = min(self.jobs, len(argvs))
        env = self.env if threads is None else {**self.env, "OMP_NUM_THREADS": str(threads)}
        parts = [log if jobs == 1 else log.with_name(f"{stage}.part{i}.log") for i in range(len(argvs))]

        def run(i: int) -> int:
            with parts[i].open("a") as f:
                f.write(f"\n$ {shlex.join(argvs[i])}\n")
                f.flush()
                cmd = [str(self.bin / argvs[i][0]), *argvs[i][1:]]
                return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode

        with ThreadPoolExecutor(jobs) as pool:
            codes = list(pool.map(run, range(len(argvs))))
        failed = next((i for i, code in enumerate(codes) if code != 0), None)
        tail = parts[failed].read_text().splitlines()[-25:] if failed is not None else []
        if jobs > 1:
            with log.open("a") as f:
                for part in parts:
                    f.write(part.read_text())
                    part.unlink()
        if failed is not None:
            raise RuntimeError(f"stage {stage!r} failed: `{shlex.join(argvs[failed])}` exited {codes[failed]}; last "
                               f"lines of its output (in {log}):\n" + "\n".join(tail))  # fmt: skip

    def _check_same_scale(self) -> None:
        """A finished stage of another scale or suite in this output dir would be silently re-used: refuse."""
        for stage in STAGES:
            done = self.done_file(stage)
            if not done.is_file():
                continue
            info = json.loads(done.read_text())
            other = (info.get("scale_name", self.cfg.scale), info.get("suite", "piperx"))
            if other != (self.cfg.scale, self.cfg.suite):
                raise ValueError(f"{self.out} holds a --scale={other[0]} --suite={other[1]} run ({done.name}); "
                                 f"this is --scale={self.cfg.scale} --suite={self.cfg.suite}: give another "
                                 "--output_dir")  # fmt: skip

    def run(self) -> Path:
        """Run the stages of ``--stages`` in order; returns where the report is (written by the report stage)."""
        self._check_same_scale()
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
            extra = getattr(self, f"stage_{stage}")() or {}
            self.done_file(stage).write_text(json.dumps({"stage": stage, "seconds": round(time.time() - t0, 1),
                                                         "scale_name": self.cfg.scale, "suite": self.cfg.suite,
                                                         "scale": asdict(self.s),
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
        return _fingerprints(ckpt or self.final_ckpt, [mode])[mode]

    def eval_fingerprints(self) -> dict[str, str]:
        """:meth:`ckpt_fingerprint` of the evaluated checkpoint for each mode of the eval stage (weights read once)."""
        return _fingerprints(self.final_ckpt, self.eval_modes())

    def finished_run(self, mode: str, task: str, seed: int, fingerprint: str) -> dict[str, Any] | None:
        """The ``overall`` block of a finished eval run of this size, checkpoint and start seed, else None."""
        start = self.blocks.test_start(seed)
        return _finished(self.eval_dir(mode, task, seed), fingerprint, start, self.s.eval_episodes)

    def _stale(self, stage: str) -> bool:
        """A finished stage to run again: an eval stage that lacks a run of this size, checkpoint and start seed
        (``--eval_episodes``, or runs an older version made from other seeds; its finished runs are kept), or an
        alpha stage that swept nothing because ``compose_adaptive`` was not among ``--modes`` and now is, or a
        detector stage whose rollouts ran another ``--adaptive_fallback``."""
        if stage == "detector":  # its rollouts ran the other fallback's mode
            info = json.loads(self.done_file(stage).read_text())
            return info.get("adaptive_fallback", "vanilla") != self.cfg.adaptive_fallback
        if stage == "alpha":
            info = json.loads(self.done_file(stage).read_text())
            return info.get("skipped") == ALPHA_SKIPPED_NO_ADAPTIVE and "compose_adaptive" in self.cfg.modes
        if stage != "eval":
            return False
        fingerprints = self.eval_fingerprints()
        return any(not self.finished_run(m, t, k, fingerprints[m]) for m, t, k in self.eval_runs())

    # ------------------------------------------------------------------------------------ stages
    def stage_demos(self) -> None:
        s = self.s
        self.sh("demos", "rl2-make-demos", f"--env={self.cfg.suite_spec.env_type}", f"--root={self.demos}",
                f"--repo_id={DEMOS_REPO}",
                f"--tasks=[{','.join(s.in_domain)}]", f"--episodes_per_task={s.demos_per_task}",
                f"--image_size={s.image_size}", "--use_videos=false",
                *([f"--instructions_path={self.cfg.instructions_path}"] if self.cfg.instructions_path else []),
                )  # fmt: skip

    def stage_base(self) -> None:
        from lerobot_rl2.bases.tiny import make_tiny_base

        s = self.s
        init = self.out / "base_init"
        if not (init / "model.safetensors").is_file():
            inputs, outputs = self.demo_features()
            make_tiny_base("smolvla", init, input_features=inputs, output_features=outputs, chunk_size=s.chunk_size,
                           seed=0)  # fmt: skip
        train_dir = self.out / "base"
        last = train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        if last.is_file():  # interrupted: resume from the last checkpoint
            self.sh("base", "lerobot-train", f"--config_path={last}", "--resume=true")
            return
        self.sh("base", "lerobot-train", f"--policy.path={init}", f"--dataset.repo_id={DEMOS_REPO}",
                f"--dataset.root={self.demos}", f"--steps={s.base_steps}", f"--batch_size={s.base_batch}",
                f"--save_freq={max(1, s.base_steps // 4)}", "--num_workers=0", "--policy.push_to_hub=false",
                f"--policy.optimizer_lr={s.base_lr}", f"--policy.scheduler_warmup_steps={min(100, s.base_steps // 10)}",
                f"--policy.scheduler_decay_steps={s.base_steps}", f"--policy.scheduler_decay_lr={s.base_lr / 100}",
                f"--policy.device={self.cfg.device}", f"--output_dir={train_dir}", "--wandb.enable=false",
                "--log_freq=50")  # fmt: skip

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

    def stage_latents(self) -> None:
        self.sh("latents", "rl2-extract-latents", f"--repo_id={DEMOS_REPO}", f"--root={self.demos}",
                f"--base_policy_path={self.base_ckpt}", f"--output_dir={self.out / 'latents'}", "--horizon=4",
                "--keep_images=false", f"--device={self.cfg.device}")  # fmt: skip

    def _head_args(self) -> list[str]:
        s = self.s
        action_dim = next(iter(self.demo_features()[1].values())).shape[0]  # the head covers the whole action
        return [f"--policy.steering.hidden_dim={s.head_hidden}", f"--policy.steering.num_critics={s.head_critics}",
                "--policy.steering.horizon=4", f"--policy.steering.action_dims={action_dim}"]  # fmt: skip

    def stage_steering(self) -> None:
        s = self.s
        train_dir = self.out / "steering"
        last = train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        if last.is_file():
            self.sh("steering", "lerobot-train", f"--config_path={last}", "--resume=true")
            return
        self.sh("steering", "lerobot-train", "--policy.type=rl2", f"--policy.base_policy_path={self.base_ckpt}",
                *self._head_args(), f"--dataset.repo_id={DEMOS_REPO}_rl2_latents",
                f"--dataset.root={self.out / 'latents'}", f"--steps={s.steering_steps}",
                f"--batch_size={s.steering_batch}", f"--save_freq={max(1, s.steering_steps // 4)}", "--num_workers=0",
                "--policy.push_to_hub=false", f"--policy.device={self.cfg.device}", f"--output_dir={train_dir}",
                "--wandb.enable=false", "--log_freq=100")  # fmt: skip

    def _sampling_args(self, rephrases_path: str | Path | None = None) -> list[str]:
        s = self.s
        return [f"--policy.rephrases_path={rephrases_path or self.cfg.rephrases_path}",
                f"--policy.sampling.num_prompts={s.num_prompts}",
                f"--policy.sampling.samples_per_prompt={s.samples_per_prompt}"]  # fmt: skip

    def instruction(self, task: str, task_file: str | None = None) -> str:
        """The instruction the suite's env gives ``task`` (PiperX: from ``task_file`` or the bundled tasks)."""
        if self.cfg.suite_spec.env_type == "metaworld":
            from lerobot.envs.metaworld import TASK_DESCRIPTIONS

            return TASK_DESCRIPTIONS[task.removeprefix("metaworld-")]
        from lerobot_rl2.sim.tasks import get_task

        return get_task(task, task_file).instruction

    def detector_collections(self) -> tuple[list[list[str]], list[Path]]:
        """The detector stage's ``rl2-collect-rollouts`` commands and their roots: the base's own rollouts on its
        tasks, then the same tasks under other wordings of their instructions (the rephrases table, the unseen
        detector wordings). PiperX takes a reworded task as a task file (``--env.task_file``); envs that fix their
        instruction (Meta-World) are told it by ``rl2-collect-rollouts --reworded_tasks``."""
        s = self.s
        tasks = s.in_domain
        task_file = s.detector_task_file
        if task_file:
            from lerobot_rl2.sim.tasks import load_task_file

            tasks = list(load_task_file(task_file))
        roots = [self.out / "rollouts"]
        collect = [self._rollouts_argv(tasks, task_file, s.rollout_episodes, s.rollout_seeds, roots[0])]
        # rollouts under other wordings of the instructions: (wordings table, name, task suffix, episodes, seed offset)
        variants = []
        if s.detector_rephrase_episodes:
            from lerobot_rl2.data.rephrases import load_rephrases

            variants.append((load_rephrases(self.cfg.rephrases_path), "rephrased", "rephrase",
                             s.detector_rephrase_episodes, 1))  # fmt: skip
        if s.detector_wording_episodes and self.cfg.detector_wordings_path:
            wordings = self.unseen_wordings(self.cfg.detector_wordings_path, tasks, task_file)
            variants.append((wordings, "unseen_wordings", "wording", s.detector_wording_episodes, 2))
        # in rephrase mode every reworded instruction needs rephrases of its own: the other wordings of its row
        reph = None if self.cfg.adaptive_fallback == "vanilla" else self.wording_rephrases(
            [self.cfg.rephrases_path, *([self.cfg.detector_wordings_path] if self.cfg.detector_wordings_path else [])],
            self.out / DETECTOR_REPHRASES)  # fmt: skip
        for table, name, suffix, episodes, seed in variants:
            path, seeds = self.out / DETECTOR_VARIANT_TASKS[name], [max(s.rollout_seeds) + seed]
            if self.cfg.suite_spec.env_type == "piperx":
                from lerobot_rl2.sim.tasks import rephrased_tasks, save_task_file

                specs = rephrased_tasks(tasks, table, task_file, suffix=suffix)
                roots.append(self.out / f"rollouts_{name}")
                collect.append(self._rollouts_argv(list(specs), str(save_task_file(specs, path)), episodes, seeds,
                                                   roots[-1], rephrases=reph))  # fmt: skip
            else:
                from lerobot_rl2.data.rephrases import reworded
                from lerobot_rl2.data.rollouts import save_reworded_tasks

                told = reworded({task: self.instruction(task) for task in tasks}, table, suffix)
                save_reworded_tasks(told, path)
                for task in tasks:  # one collection per env task (a failed Meta-World episode costs a minute)
                    roots.append(self.out / f"rollouts_{name}" / task)
                    names = [n for n, (t, _) in told.items() if t == task]
                    collect.append(self._rollouts_argv(names, task_file, episodes, seeds, roots[-1], path, task,
                                                       rephrases=reph))  # fmt: skip
        if s.detector_other_episodes:
            for task in self.detector_other_tasks():  # one collection per env task, as above
                roots.append(self.out / DETECTOR_OTHER_TASKS / task)
                collect.append(self._rollouts_argv([task], None, s.detector_other_episodes,
                                                   [max(s.rollout_seeds) + 3], roots[-1]))  # fmt: skip
        return collect, roots

    def detector_other_tasks(self) -> list[str]:
        """:attr:`Scale.detector_other_tasks`, refused if one of them is trained or evaluated on, or its
        instruction is a wording the base was trained on or a mode is evaluated with (it would leak the test)."""
        from lerobot_rl2.data.rephrases import shared_wordings

        s = self.s
        clash = [t for t in s.detector_other_tasks if t in [*s.in_domain, *s.ood]]
        if clash:
            raise ValueError(f"detector_other_tasks {clash} are trained or evaluated on: the detector's other tasks "
                             "must be ones the base never saw and no mode is evaluated on")  # fmt: skip
        clash = shared_wordings([self.instruction(t) for t in s.detector_other_tasks], self.known_wordings())
        if clash:
            raise ValueError(f"the instructions {clash} of detector_other_tasks are trained on or evaluated: pick "
                             "other tasks for the detector's rollouts")  # fmt: skip
        return list(s.detector_other_tasks)

    def stage_detector(self) -> dict[str, Any] | None:
        s = self.s
        collect, roots = self.detector_collections()
        fallback = {"adaptive_fallback": self.cfg.adaptive_fallback}
        self.sh_many("detector", collect, threads=RUN_THREADS)  # ``--jobs`` at a time, like the evaluations
        from lerobot_rl2.data.rollouts import RolloutError, load_rollouts
        from lerobot_rl2.heads.detector_training import check_trainable

        try:
            check_trainable([r for root in roots for r in load_rollouts(root)[0]])
        except RolloutError as e:  # a weak base: report compose_adaptive as not evaluated, say why, go on
            logger.warning("no failure detector: %s", e)
            with (self.out / "logs" / "detector.log").open("a") as f:
                f.write(f"\nno failure detector: {e}\n")
            return {"detector_problem": str(e), **fallback}
        self.sh("detector", "rl2-train-detector", f"--rollouts=[{','.join(map(str, roots))}]",
                f"--policy.path={self.verified_ckpt}", f"--output_dir={self.out / 'detector'}",
                f"--policy.sampling.adaptive_fallback={self.cfg.adaptive_fallback}",
                f"--epochs={s.detector_epochs}", f"--grid.seeds=[{','.join(map(str, s.detector_grid_seeds))}]",
                f"--grid.lambda_regs=[{','.join(map(str, s.detector_lambda_regs))}]",
                f"--detect_by={s.detector_detect_by}", f"--device={self.cfg.device}")  # fmt: skip
        return fallback

    def unseen_wordings(self, path: str, tasks: list[str], task_file: str | None = None) -> dict[str, list[str]]:
        """A table of unseen wordings (``--detector_wordings_path`` / ``--alpha_wordings_path``), refused if one of
        them is a wording the base was trained on or a mode is evaluated with (the instruction of an evaluated task
        or of ``tasks``, from ``task_file``, or one of their rephrases), or, for the alpha stage's, a detector
        wording."""
        from lerobot_rl2.data.rephrases import load_rephrases, shared_wordings

        wordings = load_rephrases(path)
        known = self.known_wordings(tasks, task_file)
        if path == self.cfg.alpha_wordings_path and self.cfg.detector_wordings_path:
            known += [w for ws in load_rephrases(self.cfg.detector_wordings_path).values() for w in ws[1:]]
        clash = shared_wordings([w for ws in wordings.values() for w in ws[1:]], known)
        if clash:
            raise ValueError(f"{path}: {clash} are not unseen wordings (trained on, evaluated, rephrases of an "
                             "evaluated instruction, or, for the alpha stage, the detector's); they would leak the "
                             "test prompts into the detector or its α. Remove them from that file.")  # fmt: skip
        return wordings

    def known_wordings(self, tasks: tuple[str, ...] | list[str] = (), task_file: str | None = None) -> list[str]:
        """The wordings the base was trained on (``--instructions_path``) and every phrasing (the instruction and its
        rephrases) of the evaluated tasks and of ``tasks`` (from ``task_file``): what the detector's unseen data must
        not hold."""
        from lerobot_rl2.data.rephrases import load_rephrases, phrasings

        rephrases = load_rephrases(self.cfg.rephrases_path)
        known = [p for ps in load_rephrases(self.cfg.instructions_path).values() for p in ps] if (
            self.cfg.instructions_path) else []  # fmt: skip
        for task in [*self.s.in_domain, *self.s.ood]:
            known += phrasings(rephrases, self.instruction(task))
        for task in tasks:
            known += phrasings(rephrases, self.instruction(task, task_file))
        return known

    def _rollouts_argv(self, tasks: list[str], task_file: str | None, episodes: int, seeds: list[int],
                       root: Path, reworded: Path | None = None, env_task: str | None = None,
                       rephrases: Path | None = None) -> list[str]:  # fmt: skip
        """The command collecting the rollouts the detector learns from on ``tasks``, with latents: the policy in the
        mode ``compose_adaptive`` runs unflagged (``--adaptive_fallback``: the base alone, or ``rephrase``)
        (``reworded``: an ``rl2-collect-rollouts --reworded_tasks`` file naming ``tasks``, all of them the env task
        ``env_task``; ``rephrases``: another ``--policy.rephrases_path``)."""
        env = self.env_args(env_task or tasks[0], rollouts=True, task_file=task_file)
        return ["rl2-collect-rollouts", *([f"--reworded_tasks={reworded}"] if reworded else []),
                f"--policy.path={self.verified_ckpt}", f"--policy.mode={self.cfg.adaptive_fallback}",
                *self._sampling_args(rephrases), *env, f"--tasks=[{','.join(tasks)}]",
                f"--episodes_per_seed={episodes}",
                f"--seeds=[{','.join(map(str, seeds))}]", f"--batch_size={self.s.env_batch}", f"--root={root}",
                f"--device={self.cfg.device}"]  # fmt: skip

    def eval_dir(self, mode: str, task: str, seed: int) -> Path:
        return self.out / "eval" / mode / task / f"seed{seed}"

    def stage_verifier(self) -> dict[str, Any]:
        if self.cfg.verifier != "contrastive":
            return {"verifier": self.cfg.verifier}
        # the verifier judges the whole executed chunk (the bases here execute all chunk_size actions)
        self.sh("verifier", "rl2-train-verifier", f"--dataset_root={self.demos}", f"--dataset_repo_id={DEMOS_REPO}",
                f"--policy.path={self.steering_ckpt}", *self._sampling_args(),
                f"--rephrases_path={self.cfg.rephrases_path}", f"--steps={self.s.verifier_steps}",
                f"--candidate_frames={self.s.verifier_candidate_frames}",
                f"--verifier.chunk={self.s.chunk_size}", f"--verifier.camera={self.verifier_camera()}",
                f"--output_dir={self.out / 'verifier'}",
                f"--device={self.cfg.device}")  # fmt: skip
        report = json.loads((self.out / "verifier" / "verifier_report.json").read_text())
        keep = ("top1", "chance", "rank_", "n_ranked")
        return {"verifier": "contrastive", **{k: v for k, v in report.items() if k.startswith(keep)}}

    def eval_modes(self) -> list[str]:
        """The modes evaluated: ``compose_adaptive`` needs a calibrated detector."""
        return [m for m in self.cfg.modes if not (m == "compose_adaptive" and self.detector_problem)]

    def eval_runs(self) -> list[tuple[str, str, int]]:
        """(mode, task, seed) of every lerobot-eval run of the eval stage, in run order."""
        s = self.s
        return [(m, t, k) for m in self.eval_modes() for t in s.in_domain + s.ood for k in s.eval_seeds]

    def stage_eval(self) -> None:
        s = self.s
        fingerprints = self.eval_fingerprints()
        runs = []
        for mode, task, seed in self.eval_runs():
            if self.finished_run(mode, task, seed, fingerprints[mode]):
                continue
            out, start = self.eval_dir(mode, task, seed), self.blocks.test_start(seed)
            argv = self._eval_argv(self.final_ckpt, mode, task, s.eval_episodes, start, out)
            runs.append((argv, out, start, fingerprints[mode]))
        self.write_run_info()  # the choices, before any test seed is read
        self._evaluate("eval", runs, self.final_ckpt, block="test")

    def write_run_info(self) -> dict[str, Any]:
        """``run.json``: what the run chose before its test eval (verifier, α and the validation runs behind it,
        modes left out and why) and its command; ``rl2-report`` shows it beside the numbers."""
        done = self.done_file("alpha")
        sweep = json.loads(done.read_text()) if done.is_file() else {}
        keys = ("alpha", "task_alphas", "unseen_alpha", "chosen", "ranked", "success", "steering_beats_base", "seed")
        info = {"suite": self.cfg.suite, "suite_title": self.cfg.suite_spec.title, "scale": self.cfg.scale,
                "command": self.cfg.command(), "code": code_version(), "verifier": self.cfg.verifier,
                "adaptive_fallback": self.cfg.adaptive_fallback,
                "alpha": {k: sweep[k] for k in keys if k in sweep},
                "seed_blocks": {name: list(getattr(self.blocks, name)) for name in ("train", "validation", "test")},
                "eval_seeds": list(self.s.eval_seeds), "episodes_per_seed": self.s.eval_episodes,
                "not_evaluated": {m: f"no failure detector: {self.detector_problem}"
                                  for m in self.cfg.modes if m not in self.eval_modes()}}  # fmt: skip
        (self.out / "run.json").write_text(json.dumps(info, indent=2) + "\n")
        return info

    def _eval_argv(self, ckpt: Path, mode: str, task: str, episodes: int, seed: int, out: Path,
                   task_file: str | None = None, rephrases: Path | None = None, extra: tuple[str, ...] = ()
                   ) -> list[str]:  # fmt: skip
        """The ``lerobot-eval`` command of one run (``extra``: more ``--policy.*`` arguments). ``compose_adaptive``
        runs write their telemetry to ``<out>/telemetry``: the episode records take the first flagged step from it."""
        if mode == "compose_adaptive":
            extra = (*extra, f"--policy.telemetry_dir={out / 'telemetry'}")
        return ["lerobot-eval", f"--policy.path={ckpt}", f"--policy.mode={mode}", *extra,
                *self._sampling_args(rephrases), f"--policy.device={self.cfg.device}",
                *self.env_args(task, task_file=task_file), f"--eval.n_episodes={episodes}",
                f"--eval.batch_size={min(episodes, self.s.env_batch)}", "--eval.use_async_envs=false",
                f"--seed={seed}", f"--output_dir={out}"]  # fmt: skip

    def _evaluate(self, stage: str, runs: list[tuple[list[str], Path, int, str]], ckpt: Path, block: str) -> None:
        """Run ``lerobot-eval`` (argv, output dir, start seed, checkpoint fingerprint) for ``ckpt``, ``--jobs`` at a
        time; each finished run records the checkpoint and start seed it was made from (:func:`_finished`). Every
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
                f.write(f"\n$ {shlex.join(argv)}\n")
        for i in run_lerobot_evals([r[0] for r in runs], self.jobs, log, desc=f"lerobot-eval ({stage})"):
            _, out, seed, fingerprint = runs[i]
            (out / "rl2_checkpoint.json").write_text(json.dumps({"path": str(ckpt), "fingerprint": fingerprint,
                                                                 "start_seed": seed}))  # fmt: skip

    def alpha_sweep_tasks(self) -> list[tuple[str, str, str | None, int]]:
        """(split, task, task file, episodes) of the alpha stage's runs: the in-domain tasks and their unseen
        wordings from ``--alpha_wordings_path`` (held out from the detector's rollouts). Never the evaluated OOD
        prompts: α is not tuned on the test."""
        s = self.s
        runs = [("in_domain", t, None, s.alpha_sweep_episodes) for t in s.in_domain if s.alpha_sweep_episodes]
        if s.alpha_sweep_wording_episodes and self.cfg.alpha_wordings_path:
            from lerobot_rl2.sim.tasks import rephrased_tasks, save_task_file

            wordings = self.unseen_wordings(self.cfg.alpha_wordings_path, s.in_domain)
            variants = rephrased_tasks(s.in_domain, wordings, suffix="sweep_wording")
            path = save_task_file(variants, self.out / "alpha" / "sweep_wording_tasks.yaml")
            runs += [("unseen_wording", t, str(path), s.alpha_sweep_wording_episodes) for t in variants]
        return runs

    def wording_rephrases(self, tables: list[str], path: Path) -> Path:
        """The deployment's rephrases table plus, for each wording in ``tables`` (rows: an instruction, then other
        wordings of it), the row's other wordings as its rephrases (what an LLM would give for a prompt the table
        does not know), written to ``path``: for runs under reworded instructions in a mode that samples prompts."""
        import yaml

        from lerobot_rl2.data.rephrases import load_rephrases

        table = {ps[0]: ps[1:] for ps in load_rephrases(self.cfg.rephrases_path).values()}
        for t in tables:
            for ps in load_rephrases(t).values():
                for w in ps[1:]:
                    table.setdefault(w, [o for o in ps[1:] if o != w])
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(table, sort_keys=False, allow_unicode=True))
        return path

    def alpha_groups(self, runs: list[tuple[str, str, str | None, int]], det: dict[str, Any],
                     band_tasks: list[str]) -> tuple[dict[str, str], dict[str, list[float]]]:  # fmt: skip
        """Which α each of the alpha stage's tasks chooses, and from which candidates: an in-domain task with a
        band of its own chooses that band's α on its own runs (the group is the task; candidates: its top-k by
        balanced accuracy on its own validation rollouts, the pooled ranking where those lack an outcome); every
        other instruction runs the combined band, and they choose its α together (group :data:`COMBINED_GROUP`:
        the unseen wordings, and in-domain tasks without a band of their own). → (task → group, group → α)."""
        top = [float(a) for a in det["top_alphas"]]
        per_task = det.get("top_alphas_per_task", {})
        group, ranked = {}, {}
        for split, task, _, _ in runs:
            instruction = self.instruction(task) if split == "in_domain" else None
            if instruction in band_tasks:
                group[task] = task
                ranked[task] = [float(a) for a in per_task.get(instruction, top)]
            else:
                group[task] = COMBINED_GROUP
                ranked[COMBINED_GROUP] = [float(a) for a in det.get("top_alphas_unseen", top)]
        return group, ranked

    def stage_alpha(self) -> dict[str, Any]:
        """The paper's α heuristic, second half: per task for the in-domain tasks (their own bands,
        ``rl2_state.json``'s ``detector.task_alphas``), pooled for instructions without a band (the combined band,
        ``detector.unseen_alpha``), as :meth:`alpha_groups` says. Each candidate α runs ``compose_adaptive`` on its
        group's tasks from the validation seed block, and so do ``vanilla`` and ``compose_always`` (the base alone,
        the steering alone). The best mean success wins, a tie broken as
        :func:`~lerobot_rl2.heads.conformal.select_swept_alpha` says. The choices go into ``alpha/pretrained_model``, the
        checkpoint the eval stage then uses."""
        import shutil

        report = self.out / "detector" / "detector_report.json"
        if "compose_adaptive" not in self.cfg.modes:  # run again once it is (:meth:`_stale`)
            return {"alpha": None, "skipped": ALPHA_SKIPPED_NO_ADAPTIVE}
        if self.detector_problem or not report.is_file():
            return {"alpha": None}
        runs = self.alpha_sweep_tasks()
        det = json.loads(report.read_text())
        if not runs or len(det["top_alphas"]) < 2:
            return {"alpha": None, "alphas": det["top_alphas"]}
        src = self.detector_ckpt
        state = RL2State.load(src)
        group, ranked = self.alpha_groups(runs, det, state.detector.instructions)
        success = self._alpha_sweep(runs, group, ranked, src)
        chosen, beats = choose_swept_alphas(ranked, success)
        task_alphas = {self.instruction(g): a for g, a in chosen.items() if g != COMBINED_GROUP}
        unseen = chosen.get(COMBINED_GROUP, det.get("chosen_unseen_alpha", det["chosen_alpha"]))
        final = self.out / "alpha" / "pretrained_model"
        shutil.rmtree(final, ignore_errors=True)
        shutil.copytree(src, final)
        state.detector.task_alphas, state.detector.unseen_alpha = task_alphas, unseen
        state.detector.__post_init__()  # validates the choices against the stored bands
        state.save(final)
        logger.info("alpha sweep: %s -> task alphas %s, unseen_alpha %s", success, task_alphas, unseen)
        return {"alpha": state.detector.alpha, "task_alphas": task_alphas, "unseen_alpha": unseen,
                "chosen": chosen, "ranked": ranked, "success": success, "steering_beats_base": beats,
                "seed": self.blocks.validation_start()}  # fmt: skip

    def _alpha_sweep(self, runs: list[tuple[str, str, str | None, int]], group: dict[str, str],
                     ranked: dict[str, list[float]], src: Path) -> dict[str, dict[str, float]]:  # fmt: skip
        """Run the alpha stage's validation runs of ``src`` (kept when finished) → group → label (``alpha<α>``,
        ``vanilla``, ``compose_always``) → mean success (%) over the group's tasks."""
        import numpy as np

        fingerprint, start = self.ckpt_fingerprint(src), self.blocks.validation_start()
        tables = [self.cfg.alpha_wordings_path] if self.cfg.alpha_wordings_path else []
        rephrases = self.wording_rephrases(tables, self.out / "alpha" / "rephrases.yaml")
        # (label, mode, extra --policy args, task, task file, episodes); a label's runs live in alpha/<label>/<task>
        sweep = []
        for _, task, task_file, episodes in runs:
            for a in ranked[group[task]]:
                extra = (f"--policy.detector.alpha={a}", f"--policy.detector.unseen_alpha={a}")
                sweep.append((f"alpha{a}", "compose_adaptive", extra, task, task_file, episodes))
            sweep += [(mode, mode, (), task, task_file, episodes) for mode in ALPHA_SWEEP_REFERENCE_MODES]
        todo = []
        for label, mode, extra, task, task_file, episodes in sweep:
            out = self.out / "alpha" / label / task
            if _finished(out, fingerprint, start, episodes) is None:
                argv = self._eval_argv(src, mode, task, episodes, start, out, task_file, rephrases, extra)
                todo.append((argv, out, start, fingerprint))
        self._evaluate("alpha", todo, src, block="validation")
        rates: dict[str, dict[str, list[float]]] = {}
        for label, _, _, task, _, episodes in sweep:
            overall = _finished(self.out / "alpha" / label / task, fingerprint, start, episodes)
            rates.setdefault(group[task], {}).setdefault(label, []).append(float(overall["pc_success"]))
        return {g: {label: float(np.mean(r)) for label, r in per.items()} for g, per in rates.items()}

    def stage_report(self) -> None:
        """The episode records of every eval run (``episodes.jsonl``) and the stage times (``stages.json``), then
        ``rl2-report`` on the records."""
        from lerobot_rl2.evidence.records import run_records, write_episodes
        from lerobot_rl2.evidence.report import write_report

        records, fingerprints = [], self.eval_fingerprints()
        for mode, task, seed in self.eval_runs():
            if self.finished_run(mode, task, seed, fingerprints[mode]):  # this size, checkpoint and start seed
                split = "in_domain" if task in self.s.in_domain else "ood"
                records += run_records(self.eval_dir(mode, task, seed), suite=self.cfg.suite, scale=self.cfg.scale,
                                       task=task, split=split, mode=mode, seed_block="test", seed=seed)  # fmt: skip
        if not records:
            raise RuntimeError(f"no finished eval run in {self.out / 'eval'}: run the eval stage first "
                               "(rl2-pipeline --stages='[eval,report]')")  # fmt: skip
        if not (self.out / "run.json").is_file():
            self.write_run_info()
        write_episodes(records, self.out / "episodes.jsonl")
        seconds = {st: json.loads(self.done_file(st).read_text())["seconds"] for st in STAGES
                   if self.done_file(st).is_file()}  # fmt: skip
        (self.out / "stages.json").write_text(json.dumps({"seconds": seconds, "jobs": self.jobs}, indent=2) + "\n")
        print(write_report(self.out / "episodes.jsonl").read_text())


def choose_swept_alphas(ranked: dict[str, list[float]], success: dict[str, dict[str, float]]
                        ) -> tuple[dict[str, float], dict[str, bool | None]]:  # fmt: skip
    """Each group's α from its sweep (:func:`~lerobot_rl2.heads.conformal.select_swept_alpha`: the best success, a tie
    broken by whether ``compose_always`` beat ``vanilla`` on the group's runs) → (chosen, steering beat base)."""
    from lerobot_rl2.heads.conformal import select_swept_alpha

    chosen, beats = {}, {}
    for g, m in success.items():
        gain = m["compose_always"] - m["vanilla"]
        beats[g] = None if gain == 0 else bool(gain > 0)
        chosen[g] = select_swept_alpha(ranked[g], {a: m[f"alpha{a}"] for a in ranked[g]}, beats[g])
    return chosen, beats


def code_version() -> dict[str, Any]:
    """The git commit of this package's checkout and whether it had uncommitted changes (``{}`` when the package is
    not a git checkout, e.g. an installed wheel: then its version)."""
    from importlib.metadata import version

    def git(*args: str) -> str:
        r = subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, timeout=30)
        return r.stdout.strip() if r.returncode == 0 else ""

    commit = git("rev-parse", "HEAD") if (REPO_ROOT / ".git").exists() else ""
    if not commit:
        return {"version": version("lerobot_policy_rl2")}
    return {"commit": commit, "uncommitted_changes": bool(git("status", "--porcelain", "--untracked-files=no"))}


def _fingerprints(ckpt: Path, modes: list[str | None]) -> dict[str | None, str]:
    """:meth:`Pipeline.ckpt_fingerprint` of ``ckpt`` for each of ``modes``, its weights read once. A mode that runs no
    detector (all but ``compose_adaptive``; ``None``: the whole checkpoint) leaves out the detector's config and
    weights, so its runs stay valid when the detector is retrained or the alpha stage picks another α."""
    import hashlib

    config = json.loads((ckpt / "config.json").read_text())
    config.pop("pretrained_path", None)
    state_file = ckpt / STATE_FILE
    state = json.loads(state_file.read_text()) if state_file.is_file() else {}
    tensors = _safetensors_parts(ckpt / "model.safetensors")
    out = {}
    for mode in modes:
        detects = mode is None or mode == "compose_adaptive"
        c = {k: v for k, v in config.items() if detects or k != "detector"}
        learned = {k: v for k, v in state.items() if detects or k != "detector"}  # rl2_state.json: bands, α
        h = hashlib.sha256(json.dumps([c, learned], sort_keys=True).encode())
        for name in sorted(tensors):
            if detects or not name.startswith(DETECTOR_WEIGHTS):
                h.update(name.encode())
                h.update(tensors[name][0])
                h.update(tensors[name][1])
        out[mode] = h.hexdigest()[:16]
    return out


def _safetensors_parts(path: Path) -> dict[str, tuple[bytes, memoryview]]:
    """Each tensor of a safetensors file: its dtype and shape (JSON) and its raw bytes, read without a framework (the
    format: an 8-byte little-endian header size, a JSON header of data offsets, the data)."""
    raw = memoryview(path.read_bytes())
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(bytes(raw[8 : 8 + n]))
    header.pop("__metadata__", None)
    data = raw[8 + n :]
    return {name: (json.dumps([t["dtype"], t["shape"]]).encode(), data[t["data_offsets"][0] : t["data_offsets"][1]])
            for name, t in header.items()}  # fmt: skip


def _finished(out: Path, fingerprint: str, start_seed: int, episodes: int) -> dict[str, Any] | None:
    """The ``overall`` block of the lerobot-eval run in ``out`` if it was made from this checkpoint and start seed
    with this many episodes, else None."""
    info, ckpt = out / "eval_info.json", out / "rl2_checkpoint.json"
    if not (info.is_file() and ckpt.is_file()):
        return None
    made = json.loads(ckpt.read_text())
    if made["fingerprint"] != fingerprint or made.get("start_seed") != start_seed:
        return None
    overall = json.loads(info.read_text())["overall"]
    return overall if overall["n_episodes"] == episodes else None

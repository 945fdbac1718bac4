"""What an ``rl2-pipeline`` run is: its command-line options (:class:`PipelineConfig`), the sizes of each
``--scale`` (:class:`Scale`) and the suite it runs on (:class:`Suite`).

The numbers live in the suites' tables, package data: ``lerobot_rl2/configs/suite_<suite>.yaml`` holds a suite's env,
language tables, seed blocks and the fields of each scale. This module only reads and checks them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from lerobot_rl2.configs import resolve_table
from lerobot_rl2.configuration_rl2 import ADAPTIVE_FALLBACKS
from lerobot_rl2.evidence.seeds import seed_blocks

STAGES = ("demos", "base", "latents", "steering", "verifier", "detector", "alpha", "eval", "report")
MODES = ["vanilla", "repeated", "rephrase", "compose_always", "compose_adaptive"]
VERIFIERS = ("contrastive", "critic")
STEERING_DATA = ("demos", "demos+rollouts")  # what the steering head learns from (--steering_data)
# the detector's rollouts under other wordings of its tasks' instructions: their task files
DETECTOR_VARIANT_TASKS = {
    "rephrased": "detector_rephrased_tasks.yaml",
    "unseen_wordings": "detector_wording_tasks.yaml",
}
DETECTOR_REPHRASES = "detector_rephrases.yaml"  # rephrase mode: rephrases of the reworded instructions
DETECTOR_OTHER_TASKS = "rollouts_other_tasks"  # the detector's rollouts on tasks never trained nor evaluated on
# what each stage writes under the output dir: ``--redo`` removes it before the stage runs again
STAGE_OUTPUTS = {"demos": ["demos"], "base": ["base_init", "base"],
                 "latents": ["latents", "latents.parts", "steering_rollouts", "latents_rollouts",
                             "latents_rollouts.parts", "latents_mixed"],
                 "steering": ["steering"],
                 "detector": ["rollouts", "rollouts.made_by.json",
                              *(f"rollouts_{name}{suffix}" for name in DETECTOR_VARIANT_TASKS
                                for suffix in ("", ".made_by.json")),
                              *DETECTOR_VARIANT_TASKS.values(), DETECTOR_REPHRASES, DETECTOR_OTHER_TASKS,
                              "detector"],
                 "verifier": ["verifier"], "alpha": ["alpha"], "eval": ["eval"],
                 "report": ["episodes.jsonl", "stages.json", "results.md", "results.json",
                            "results.png"]}  # fmt: skip
DEMOS_REPO = "local/rl2_pipeline_demos"


def eval_start_seed(seed: int, suite: str = "piperx") -> int:
    """lerobot-eval's ``--seed`` for the pipeline's eval seed ``seed`` (lerobot-eval resets episode i with
    ``--seed`` + i): its part of the suite's test seed block."""
    return seed_blocks(suite).test_start(seed)


@dataclass
class Scale:
    """Sizes of one run (one ``scales:`` entry of a suite table). ``smoke``: CI (minutes); ``small`` and
    ``small_strong`` (PiperX's default, a stronger base): for 2 CPU cores; ``paper``: for a GPU."""

    demos_per_task: int
    image_size: int
    base_steps: int
    base_batch: int
    base_lr: float  # peak; cosine decay to 1 % of it over base_steps after a short warm-up
    chunk_size: int
    steering_horizon: int  # H: the steering head's action steps (rl2-extract-latents --horizon, chunked TD)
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
    alpha_sweep_wordings: int = 0  # unseen wordings per task the sweep runs, the table's first ones (0: all of them)
    # α is chosen by balanced accuracy counting a failure as detected only when flagged in the first half of the
    # episode (rl2-train-detector --detect_by): flagged anywhere, the surest, latest band wins, too late to steer
    detector_detect_by: float = 0.5
    # envs stepped together in evals and rollouts (one policy call each step). A vector env steps its finished envs
    # until the last one is done, so where a step is dear (Meta-World's 480² renders) 1 is cheaper: each episode
    # then costs its own length, not the longest of its batch
    env_batch: int = 10
    # --steering_data=demos+rollouts: the base's own rollouts (episodes per seed and in-domain task, training-block
    # seeds other than the detector's) that the steering head learns from beside the demos, with their failures
    steering_rollout_episodes: int = 0
    steering_rollout_seeds: list[int] = field(default_factory=lambda: [10])
    # the first-step novelty test's α beside SAFE's band in compose_adaptive's gate (--novelty_alpha); 0: SAFE's
    # band alone. Set in the checkpoint the alpha stage writes (with the swept α, or the detector's if none is swept)
    novelty_alpha: float = 0.0


@dataclass(frozen=True)
class Suite:
    """What a run is made on (``suite_<name>.yaml``): a LeRobot env type, its language tables and its scales."""

    name: str
    env_type: str
    title: str  # for the report
    rephrases: Path  # test-time rephrases of every task's instruction (--policy.rephrases_path)
    instructions: Path  # training-time phrasings of the in-domain instructions (the demos' language augmentation)
    scales: dict[str, Scale]
    default_scale: str  # the scale rl2-pipeline runs without --scale
    # unseen wordings of the in-domain instructions for the detector's rollouts (Scale.detector_wording_episodes)
    detector_wordings: Path | None = None
    # more of them, held out from the detector too, for the alpha stage (Scale.alpha_sweep_wording_episodes)
    alpha_wordings: Path | None = None


def _suite_table(name: str) -> dict[str, Any]:
    import yaml

    return yaml.safe_load(resources.files("lerobot_rl2.configs").joinpath(f"suite_{name}.yaml").read_text())


def check_novelty_alpha(alpha: float, name: str) -> None:
    """A novelty test's α for the pipeline (``name``: where it was given): in (0, 1), or 0 for SAFE's band alone."""
    if not 0 <= alpha < 1:
        raise ValueError(f"{name}={alpha}: give an α in (0, 1), e.g. 0.1, or 0 for SAFE's band alone")


def _scale(values: dict[str, Any], where: str) -> Scale:
    """A :class:`Scale` from a table's fields, refusing unknown or missing ones (named with ``where``)."""
    known = {f.name for f in fields(Scale)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown Scale fields {unknown}; known: {sorted(known)}")
    try:  # lists of their own: a table's merge keys (<<: *small) share them between scales
        scale = Scale(**{k: list(v) if isinstance(v, list) else v for k, v in values.items()})
    except TypeError as e:
        raise ValueError(f"{where}: {e}") from None
    check_novelty_alpha(scale.novelty_alpha, f"{where}.novelty_alpha")
    if scale.detector_task_file:  # rl2:<name> or a path, as everywhere a table is taken
        path = resolve_table(scale.detector_task_file, f"{where}.detector_task_file")
        scale = replace(scale, detector_task_file=str(path))
    return scale


def load_suite(name: str) -> Suite:
    """The suite ``name`` from its table; its scales are the table's ``scales``, or those of the ``scales_from``
    suite that ``scale_overrides`` names, with its changes applied; ``default_scale`` names one of them."""
    table = _suite_table(name)
    where = f"lerobot_rl2/configs/suite_{name}.yaml"
    if "scales_from" in table:
        parent = _suite_table(table["scales_from"])["scales"]
        overrides = table.get("scale_overrides") or {}
        unknown = sorted(set(overrides) - set(parent))
        if unknown:
            raise ValueError(f"{where}: scale_overrides names {unknown}, not scales of suite_{table['scales_from']}"
                             f".yaml ({sorted(parent)})")  # fmt: skip
        raw = {k: {**parent[k], **(v or {})} for k, v in overrides.items()}
    else:
        raw = table["scales"]
    default = table.get("default_scale")
    if default not in raw:
        raise ValueError(f"{where}: default_scale={default!r} must name one of its scales, {sorted(raw)}")
    tables = {k: resolve_table(table[k], f"{where}: {k}") if table.get(k) else None
              for k in ("rephrases", "instructions", "detector_wordings", "alpha_wordings")}  # fmt: skip
    return Suite(name=name, env_type=table["env_type"], title=table["title"], default_scale=default,
                 scales={k: _scale(v, f"{where}: scales.{k}") for k, v in raw.items()}, **tables)  # fmt: skip


def suite_names() -> list[str]:
    """The suites the package ships a table for (``suite_<name>.yaml``)."""
    return sorted(p.name[len("suite_") : -len(".yaml")] for p in resources.files("lerobot_rl2.configs").iterdir()
                  if p.name.startswith("suite_") and p.name.endswith(".yaml"))  # fmt: skip


SUITES = {name: load_suite(name) for name in suite_names()}


@dataclass
class PipelineConfig:
    output_dir: str = "outputs/rl2_pipeline"
    scale: str | None = None  # a scale of the suite's table (piperx: smoke, small, small_strong, paper); default: its
    # default_scale (piperx: small_strong; metaworld: small)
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
    # what the steering head learns from: "demos" (expert demos only) or "demos+rollouts" (also the base's own
    # rollouts on the in-domain tasks, Scale.steering_rollout_*: failures give its critic what demos cannot)
    steering_data: str = "demos"
    # the first-step novelty test beside SAFE's band in compose_adaptive's gate (--policy.detector.novelty_alpha),
    # overriding the scale's (Scale.novelty_alpha): an α in (0, 1), set in the final checkpoint and on during the
    # alpha stage's sweep; 0: SAFE's band alone
    novelty_alpha: float | None = None
    device: str = "cpu"
    eval_episodes: int | None = None  # episodes per seed and task, overriding the scale's (e.g. 50 for the result)
    # the steering head's training steps, overriding the scale's (Scale.steering_steps); a finished steering stage of
    # another number of steps is made again, and the stages after it
    steering_steps: int | None = None
    # the eval's OOD tasks and eval seeds, overriding the scale's (a published run with its own table, e.g. the
    # OOD screen's kept tasks on eval seeds no earlier run read)
    ood_tasks: list[str] | None = None
    eval_seeds: list[int] | None = None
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
        if self.steering_steps is not None and self.steering_steps < 1:
            raise ValueError(f"--steering_steps={self.steering_steps}: give a positive number of training steps")
        if self.eval_seeds is not None and (not self.eval_seeds or min(self.eval_seeds) < 0):
            raise ValueError(f"--eval_seeds={self.eval_seeds}: give eval seeds >= 0, or leave it out for the scale's")
        if self.suite not in SUITES:
            raise ValueError(f"--suite={self.suite!r}: choose one of {sorted(SUITES)}")
        if self.scale is None:
            self.scale = SUITES[self.suite].default_scale
        if self.scale not in SUITES[self.suite].scales:
            raise ValueError(f"--scale={self.scale!r}: choose one of {sorted(SUITES[self.suite].scales)}")
        if self.ood_tasks is not None and not self.ood_tasks:
            raise ValueError("--ood_tasks is empty: name the eval's OOD tasks, or leave it out for the scale's")
        if self.ood_tasks:
            self._check_ood_tasks()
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
        if self.steering_data not in STEERING_DATA:
            raise ValueError(f"--steering_data={self.steering_data!r}: choose one of {list(STEERING_DATA)}")
        if self.steering_data != "demos" and self.sizes.steering_rollout_episodes < 1:
            raise ValueError(f"--steering_data={self.steering_data}: the scale {self.scale!r} sets no "
                             "steering_rollout_episodes in its suite table")  # fmt: skip
        if self.novelty_alpha is not None:
            check_novelty_alpha(self.novelty_alpha, "--novelty_alpha")
        bad = [s for s in [*self.stages, *self.redo] if s not in STAGES]
        if bad:
            raise ValueError(f"unknown --stages / --redo {bad}; stages are {list(STAGES)}")
        left_out = [s for s in self.redo if s not in self.stages]
        if left_out:
            raise ValueError(f"--redo={left_out} names stages that --stages={self.stages} leaves out; add them there")
        from lerobot_rl2.data.inputs import check_writable

        check_writable(self.output_dir, "--output_dir")

    def _check_ood_tasks(self) -> None:
        """``--ood_tasks`` must name tasks of the suite's env (PiperX: the sim's), none of them in-domain."""
        trained = [t for t in self.ood_tasks if t in self.suite_spec.scales[self.scale].in_domain]
        if trained:
            raise ValueError(f"--ood_tasks names the in-domain tasks {trained}: the eval runs them as in-domain")
        if self.suite_spec.env_type == "piperx":
            from lerobot_rl2.sim.tasks import TASKS

            unknown = [t for t in self.ood_tasks if t not in TASKS]
            if unknown:
                raise ValueError(f"--ood_tasks names {unknown}, not PiperX tasks; choose from {sorted(TASKS)}")

    @property
    def suite_spec(self) -> Suite:
        return SUITES[self.suite]

    @property
    def sizes(self) -> Scale:
        s = self.suite_spec.scales[self.scale]
        given = {"eval_episodes": self.eval_episodes, "ood": self.ood_tasks, "eval_seeds": self.eval_seeds,
                 "novelty_alpha": self.novelty_alpha, "steering_steps": self.steering_steps}  # fmt: skip
        return replace(s, **{k: v for k, v in given.items() if v is not None})

    def novelty_source(self) -> str:
        """Where :attr:`novelty` comes from, for errors (``<source>=<α>``): the flag, or the scale's table."""
        if self.novelty_alpha is not None:
            return "--novelty_alpha"
        return f"lerobot_rl2/configs/suite_{self.suite}.yaml: scales.{self.scale}.novelty_alpha"

    @property
    def novelty(self) -> float | None:
        """The novelty test's α this run asks for: ``--novelty_alpha``, else the scale's; None when it is 0 (off)."""
        return self.sizes.novelty_alpha or None

    def command(self) -> str:
        """The rl2-pipeline command line of this run (for the report)."""
        extra = "" if self.suite == "piperx" else f" --suite={self.suite}"
        extra += "" if self.eval_episodes is None else f" --eval_episodes={self.eval_episodes}"
        extra += "" if self.ood_tasks is None else f" --ood_tasks='[{','.join(self.ood_tasks)}]'"
        extra += "" if self.eval_seeds is None else f" --eval_seeds='[{','.join(map(str, self.eval_seeds))}]'"
        extra += "" if self.modes == list(MODES) else f" --modes='[{','.join(self.modes)}]'"
        extra += "" if self.verifier == "contrastive" else f" --verifier={self.verifier}"
        default_fallback = PipelineConfig.__dataclass_fields__["adaptive_fallback"].default
        extra += "" if self.adaptive_fallback == default_fallback else f" --adaptive_fallback={self.adaptive_fallback}"
        extra += "" if self.steering_data == "demos" else f" --steering_data={self.steering_data}"
        extra += "" if self.steering_steps is None else f" --steering_steps={self.steering_steps}"
        extra += "" if self.novelty_alpha is None else f" --novelty_alpha={self.novelty_alpha:g}"
        return f"rl2-pipeline --scale={self.scale}{extra} --output_dir={self.output_dir}"

"""The ``detector`` stage: rollouts of the verified checkpoint in the mode ``compose_adaptive`` runs unflagged
(``rl2-collect-rollouts``: in-domain tasks, their rephrases, unseen wordings, and other tasks of the suite), then the
SAFE detector and its conformal bands (``rl2-train-detector``), with the first-step novelty test fitted on the
rollouts of the tasks in their own wording (used only with ``--policy.detector.novelty_alpha``)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from lerobot_rl2.pipeline.config import DETECTOR_OTHER_TASKS, DETECTOR_REPHRASES, DETECTOR_VARIANT_TASKS
from lerobot_rl2.pipeline.jobs import RUN_THREADS
from lerobot_rl2.pipeline.runner import Pipeline
from lerobot_rl2.pipeline.wordings import known_wordings, unseen_wordings, wording_rephrases
from lerobot_rl2.sim.metaworld import render_environ

logger = logging.getLogger(__name__)


def detector(pipe: Pipeline) -> dict[str, Any] | None:
    s = pipe.s
    collect, roots = collections(pipe)
    fallback = {"adaptive_fallback": pipe.cfg.adaptive_fallback}
    claim_rollout_roots(pipe, roots)
    # ``--jobs`` at a time, like the evaluations, and like them rendering only the frames the policy reads
    pipe.sh_many(
        "detector",
        collect,
        threads=RUN_THREADS,
        environ=render_environ(pipe.verified_ckpt, pipe.cfg.suite_spec.env_type),
    )
    from lerobot_rl2.data.rollouts import RolloutError, load_rollouts
    from lerobot_rl2.heads.detector_training import check_trainable

    try:
        check_trainable([r for root in roots for r in load_rollouts(root)[0]])
    except RolloutError as e:  # a weak base: report compose_adaptive as not evaluated, say why, go on
        logger.warning("no failure detector: %s", e)
        with (pipe.out / "logs" / "detector.log").open("a") as f:
            f.write(f"\nno failure detector: {e}\n")
        return {"detector_problem": str(e), **fallback}
    pipe.sh("detector", "rl2-train-detector", f"--rollouts=[{','.join(map(str, roots))}]",
            f"--policy.path={pipe.verified_ckpt}", f"--policy.rephrases_path={pipe.cfg.rephrases_path}",
            f"--output_dir={pipe.out / 'detector'}", f"--novelty_rollouts=[{roots[0]}]",
            f"--policy.sampling.adaptive_fallback={pipe.cfg.adaptive_fallback}",
            f"--epochs={s.detector_epochs}", f"--grid.seeds=[{','.join(map(str, s.detector_grid_seeds))}]",
            f"--grid.lambda_regs=[{','.join(map(str, s.detector_lambda_regs))}]",
            f"--detect_by={s.detector_detect_by}", f"--device={pipe.cfg.device}")  # fmt: skip
    return fallback


MADE_BY = ".made_by.json"  # beside each rollout root (``rollouts.made_by.json``): the checkpoint collecting it


def claim_rollout_roots(pipe: Pipeline, roots: list[Path]) -> None:
    """Mark each rollout root with the checkpoint about to collect it (the verified one, in the fallback's mode),
    before collecting: a root an interrupted run of the same checkpoint left resumes; a root another checkpoint (a
    retrained base, head or verifier) or an older pipeline collected is removed and collected again, as its
    episodes would otherwise be mixed with this checkpoint's."""
    import shutil

    fingerprint = pipe.ckpt_fingerprint(pipe.verified_ckpt, mode=pipe.cfg.adaptive_fallback)
    for root in roots:
        marker = root.with_name(root.name + MADE_BY)
        made = json.loads(marker.read_text()).get("fingerprint") if marker.is_file() else None
        if root.exists() and made != fingerprint:
            logger.warning("%s holds rollouts of another checkpoint (%s, now %s): collecting them again",
                           root, made, fingerprint)  # fmt: skip
            shutil.rmtree(root)
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"path": str(pipe.verified_ckpt), "fingerprint": fingerprint}))


def collections(pipe: Pipeline) -> tuple[list[list[str]], list[Path]]:
    """The detector stage's ``rl2-collect-rollouts`` commands and their roots: the base's own rollouts on its
    tasks, then the same tasks under other wordings of their instructions (the rephrases table, the unseen
    detector wordings). PiperX takes a reworded task as a task file (``--env.task_file``); envs that fix their
    instruction (Meta-World) are told it by ``rl2-collect-rollouts --reworded_tasks``."""
    s = pipe.s
    tasks = s.in_domain
    task_file = s.detector_task_file
    if task_file:
        from lerobot_rl2.sim.tasks import load_task_file

        tasks = list(load_task_file(task_file))
    roots = [pipe.out / "rollouts"]
    collect = [pipe.rollouts_argv(tasks, task_file, s.rollout_episodes, s.rollout_seeds, roots[0])]
    # rollouts under other wordings of the instructions: (wordings table, name, task suffix, episodes, seed offset)
    variants = []
    if s.detector_rephrase_episodes:
        from lerobot_rl2.data.rephrases import load_rephrases

        variants.append((load_rephrases(pipe.cfg.rephrases_path), "rephrased", "rephrase",
                         s.detector_rephrase_episodes, 1))  # fmt: skip
    if s.detector_wording_episodes and pipe.cfg.detector_wordings_path:
        wordings = unseen_wordings(pipe, pipe.cfg.detector_wordings_path, tasks, task_file)
        variants.append((wordings, "unseen_wordings", "wording", s.detector_wording_episodes, 2))
    # in rephrase mode every reworded instruction needs rephrases of its own: the other wordings of its row
    reph = None if pipe.cfg.adaptive_fallback == "vanilla" else wording_rephrases(pipe,
        [pipe.cfg.rephrases_path, *([pipe.cfg.detector_wordings_path] if pipe.cfg.detector_wordings_path else [])],
        pipe.out / DETECTOR_REPHRASES)  # fmt: skip
    for table, name, suffix, episodes, seed in variants:
        path, seeds = pipe.out / DETECTOR_VARIANT_TASKS[name], [max(s.rollout_seeds) + seed]
        if pipe.cfg.suite_spec.env_type == "piperx":
            from lerobot_rl2.sim.tasks import rephrased_tasks, save_task_file

            specs = rephrased_tasks(tasks, table, task_file, suffix=suffix)
            roots.append(pipe.out / f"rollouts_{name}")
            collect.append(pipe.rollouts_argv(list(specs), str(save_task_file(specs, path)), episodes, seeds,
                                               roots[-1], rephrases=reph))  # fmt: skip
        else:
            from lerobot_rl2.data.rephrases import reworded, save_reworded_tasks

            told = reworded({task: pipe.instruction(task) for task in tasks}, table, suffix)
            save_reworded_tasks(told, path)
            for task in tasks:  # one collection per env task (a failed Meta-World episode is its slowest)
                roots.append(pipe.out / f"rollouts_{name}" / task)
                names = [n for n, (t, _) in told.items() if t == task]
                collect.append(pipe.rollouts_argv(names, task_file, episodes, seeds, roots[-1], path, task,
                                                   rephrases=reph))  # fmt: skip
    if s.detector_other_episodes:
        for task in other_tasks(pipe):  # one collection per env task, as above
            roots.append(pipe.out / DETECTOR_OTHER_TASKS / task)
            collect.append(pipe.rollouts_argv([task], None, s.detector_other_episodes,
                                               [max(s.rollout_seeds) + 3], roots[-1]))  # fmt: skip
    return collect, roots


def other_tasks(pipe: Pipeline) -> list[str]:
    """:attr:`Scale.detector_other_tasks`, refused if one of them is trained or evaluated on, or its
    instruction is a wording the base was trained on or a mode is evaluated with (it would leak the test)."""
    from lerobot_rl2.data.rephrases import shared_wordings

    s = pipe.s
    clash = [t for t in s.detector_other_tasks if t in [*s.in_domain, *s.ood]]
    if clash:
        raise ValueError(f"detector_other_tasks {clash} are trained or evaluated on: the detector's other tasks "
                         "must be ones the base never saw and no mode is evaluated on")  # fmt: skip
    clash = shared_wordings([pipe.instruction(t) for t in s.detector_other_tasks], known_wordings(pipe))
    if clash:
        raise ValueError(f"the instructions {clash} of detector_other_tasks are trained on or evaluated: pick "
                         "other tasks for the detector's rollouts")  # fmt: skip
    return list(s.detector_other_tasks)

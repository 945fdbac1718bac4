"""The ``alpha`` stage: the paper's α heuristic, second half, on validation seeds. Which α each task chooses from
and how a sweep picks one are :func:`lerobot_rl2.heads.conformal.alpha_groups` and
:func:`~lerobot_rl2.heads.conformal.choose_swept_alphas`; this stage runs the sweep and writes the choice into the
checkpoint's ``rl2_state.json``."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from lerobot_rl2.heads.calibration import RL2State
from lerobot_rl2.heads.conformal import COMBINED_GROUP, alpha_groups, choose_swept_alphas
from lerobot_rl2.pipeline.fingerprints import finished_overall
from lerobot_rl2.pipeline.runner import ALPHA_SKIPPED_NO_ADAPTIVE, Pipeline
from lerobot_rl2.pipeline.wordings import unseen_wordings, wording_rephrases

logger = logging.getLogger(__name__)
ALPHA_SWEEP_REFERENCE_MODES = ("vanilla", "compose_always")  # the base alone, the steering alone: the tie-break


def alpha(pipe: Pipeline) -> dict[str, Any]:
    """The paper's α heuristic, second half: per task for the in-domain tasks (their own bands,
    ``rl2_state.json``'s ``detector.task_alphas``), pooled for instructions without a band (the combined band,
    ``detector.unseen_alpha``), as :func:`~lerobot_rl2.heads.conformal.alpha_groups` says. Each candidate α runs
    ``compose_adaptive`` on its group's tasks from the validation seed block (with ``--novelty_alpha``, the
    first-step novelty test on), and so do ``vanilla`` and ``compose_always`` (the base alone, the steering alone).
    The best mean success wins, a tie broken as :func:`~lerobot_rl2.heads.conformal.select_swept_alpha` says. The
    choices (and ``--novelty_alpha``) go into ``alpha/pretrained_model``, the checkpoint the eval stage then uses.
    With nothing to sweep (no ``alpha_sweep_episodes``, or fewer than 2 α kept) the detector's balanced-accuracy
    pick stays, and that checkpoint is written only to set the novelty test; without the test there is none."""
    report = pipe.out / "detector" / "detector_report.json"
    if "compose_adaptive" not in pipe.cfg.modes:  # run again once it is (:meth:`_stale`)
        return {"alpha": None, "skipped": ALPHA_SKIPPED_NO_ADAPTIVE}
    if pipe.detector_problem or not report.is_file():
        return {"alpha": None}
    runs = sweep_tasks(pipe)
    det = json.loads(report.read_text())
    unswept = None
    if not runs or len(det["top_alphas"]) < 2:
        kept = det["top_alphas"]
        unswept = (f"the detector kept {len(kept)} α ({kept}), fewer than 2 to sweep" if runs
                   else f"the scale {pipe.cfg.scale} sets no alpha_sweep_episodes in its suite table")  # fmt: skip
        if pipe.cfg.novelty is None:  # nothing to choose, nothing to set: the detector's checkpoint is evaluated
            return {"alpha": None, "alphas": det["top_alphas"]}
    src = pipe.detector_ckpt
    state = RL2State.load(src)
    if pipe.cfg.novelty is not None:  # before any sweep run: the policy's own checks, once
        if state.detector.novelty is None:
            raise ValueError(f"{pipe.cfg.novelty_source()}={pipe.cfg.novelty:g}: {src}'s detector has no novelty "
                             "test; its detector stage fits one on the in-domain rollouts (rl2-pipeline "
                             "--redo='[detector]'), or give --novelty_alpha=0 for SAFE's band alone")  # fmt: skip
        state.detector.novelty.check_alpha(pipe.cfg.novelty, pipe.cfg.novelty_source())
    if unswept:  # the detector's own α (by balanced accuracy), the novelty test set beside its band
        write_final_checkpoint(pipe, src, state)
        logger.info("alpha stage sweeps nothing (%s): the detector's alpha %s, the novelty test at %g", unswept,
                    state.detector.alpha, pipe.cfg.novelty)  # fmt: skip
        return {"alpha": state.detector.alpha, "task_alphas": dict(state.detector.task_alphas),
                "unseen_alpha": state.detector.unseen_alpha, "unswept": unswept,
                "novelty_alpha": pipe.cfg.novelty}  # fmt: skip
    tasks = {task: pipe.instruction(task) if split == "in_domain" else None for split, task, _, _ in runs}
    group, ranked = alpha_groups(tasks, det, state.detector.instructions)
    success = sweep(pipe, runs, group, ranked, src)
    chosen, beats = choose_swept_alphas(ranked, success)
    task_alphas = {pipe.instruction(g): a for g, a in chosen.items() if g != COMBINED_GROUP}
    unseen = chosen.get(COMBINED_GROUP, det.get("chosen_unseen_alpha", det["chosen_alpha"]))
    state.detector.task_alphas, state.detector.unseen_alpha = task_alphas, unseen
    state.detector.__post_init__()  # validates the choices against the stored bands
    write_final_checkpoint(pipe, src, state)
    logger.info("alpha sweep: %s -> task alphas %s, unseen_alpha %s", success, task_alphas, unseen)
    return {"alpha": state.detector.alpha, "task_alphas": task_alphas, "unseen_alpha": unseen,
            "chosen": chosen, "ranked": ranked, "success": success, "steering_beats_base": beats,
            "seed": pipe.blocks.validation_start(), "novelty_alpha": pipe.cfg.novelty}  # fmt: skip


def write_final_checkpoint(pipe: Pipeline, src: Path, state: RL2State) -> Path:
    """``alpha/pretrained_model``, the checkpoint the eval stage uses: ``src`` with ``state`` (its α choices) and,
    when the run asks for it, the first-step novelty test on."""
    import shutil

    final = pipe.out / "alpha" / "pretrained_model"
    shutil.rmtree(final, ignore_errors=True)
    shutil.copytree(src, final)
    state.save(final)
    if pipe.cfg.novelty is not None:
        set_novelty_alpha(final, pipe.cfg.novelty)
    return final


def set_novelty_alpha(ckpt: Path, novelty_alpha: float) -> None:
    """Turn the first-step novelty test on in ``ckpt``'s config (``detector.novelty_alpha``), so every later use of
    the checkpoint (the eval stage, ``--policy.path``) runs it."""
    config = json.loads((ckpt / "config.json").read_text())
    config["detector"]["novelty_alpha"] = novelty_alpha
    (ckpt / "config.json").write_text(json.dumps(config, indent=4) + "\n")


def sweep_tasks(pipe: Pipeline) -> list[tuple[str, str, str | None, int]]:
    """(split, task, task file, episodes) of the alpha stage's runs: the in-domain tasks and their unseen
    wordings from ``--alpha_wordings_path`` (held out from the detector's rollouts). Never the evaluated OOD
    prompts: α is not tuned on the test."""
    s = pipe.s
    runs = [("in_domain", t, None, s.alpha_sweep_episodes) for t in s.in_domain if s.alpha_sweep_episodes]
    if s.alpha_sweep_wording_episodes and pipe.cfg.alpha_wordings_path:
        from lerobot_rl2.sim.tasks import rephrased_tasks, save_task_file

        wordings = unseen_wordings(pipe, pipe.cfg.alpha_wordings_path, s.in_domain)
        if s.alpha_sweep_wordings:  # each row: the instruction, then its wordings
            wordings = {k: ws[: 1 + s.alpha_sweep_wordings] for k, ws in wordings.items()}
        variants = rephrased_tasks(s.in_domain, wordings, suffix="sweep_wording")
        path = save_task_file(variants, pipe.out / "alpha" / "sweep_wording_tasks.yaml")
        runs += [("unseen_wording", t, str(path), s.alpha_sweep_wording_episodes) for t in variants]
    return runs


def sweep(pipe: Pipeline, runs: list[tuple[str, str, str | None, int]], group: dict[str, str],
                 ranked: dict[str, list[float]], src: Path) -> dict[str, dict[str, float]]:  # fmt: skip
    """Run the alpha stage's validation runs of ``src`` (kept when finished) → group → label (``alpha<α>``,
    ``vanilla``, ``compose_always``) → mean success (%) over the group's tasks."""
    import numpy as np

    fingerprint, start = pipe.ckpt_fingerprint(src), pipe.blocks.validation_start()
    tables = [pipe.cfg.alpha_wordings_path] if pipe.cfg.alpha_wordings_path else []
    rephrases = wording_rephrases(pipe, tables, pipe.out / "alpha" / "rephrases.yaml")
    # (label, mode, extra --policy args, task, task file, episodes); a label's runs live in alpha/<label>/<task>
    novelty = pipe.cfg.novelty
    gate = () if novelty is None else (f"--policy.detector.novelty_alpha={novelty}",)
    sweep = []
    for _, task, task_file, episodes in runs:
        for a in ranked[group[task]]:
            extra = (f"--policy.detector.alpha={a}", f"--policy.detector.unseen_alpha={a}", *gate)
            sweep.append((f"alpha{a}", "compose_adaptive", extra, task, task_file, episodes))
        sweep += [(mode, mode, (), task, task_file, episodes) for mode in ALPHA_SWEEP_REFERENCE_MODES]

    def where(label: str, task: str) -> Path:  # the gate with the novelty test runs apart from SAFE's alone
        test = novelty is not None and label.startswith("alpha")
        return pipe.out / "alpha" / (f"{label}_novelty{novelty}" if test else label) / task

    todo = []
    for label, mode, extra, task, task_file, episodes in sweep:
        out = where(label, task)
        if finished_overall(out, fingerprint, start, episodes) is None:
            argv = pipe.eval_argv(src, mode, task, episodes, start, out, task_file, rephrases, extra)
            todo.append((argv, out, start, fingerprint))
    pipe.evaluate_runs("alpha", todo, src, block="validation")
    rates: dict[str, dict[str, list[float]]] = {}
    for label, _, _, task, _, episodes in sweep:
        overall = finished_overall(where(label, task), fingerprint, start, episodes)
        rates.setdefault(group[task], {}).setdefault(label, []).append(float(overall["pc_success"]))
    return {g: {label: float(np.mean(r)) for label, r in per.items()} for g, per in rates.items()}

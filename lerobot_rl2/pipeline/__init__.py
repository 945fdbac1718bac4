"""``rl2-pipeline``: the whole RL² chain on the bundled sim, offline, resumable, stage by stage.

``--suite=piperx`` (default) runs it on our PiperX sim (OOD = unseen prompts of the trained tasks);
``--suite=metaworld`` on LeRobot's ``--env.type=metaworld`` with Meta-World's own scripted experts (OOD = held-out
tasks of the trained family). Each suite's env, tables, seed blocks and scales are package data:
``lerobot_rl2/configs/suite_<suite>.yaml``, read by :mod:`lerobot_rl2.pipeline.config`.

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
7. ``alpha``    — the paper's α heuristic, second half (:func:`lerobot_rl2.heads.conformal.alpha_groups`): per
   in-domain task, its own band's top-3 α by balanced accuracy each run ``compose_adaptive`` on that task; the
   combined band's on unseen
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

Layout: :mod:`.config` (options, scales, suites), :mod:`.runner` (the run directory, done and stale stages, the
commands), :mod:`.stages` (one function per stage), :mod:`.jobs` (the job runner), :mod:`.fingerprints` (which
finished runs still count), :mod:`.wordings` (leak checks on the unseen-wording tables). Method logic lives in the
package's other folders; the pipeline only runs its commands.
"""

from lerobot_rl2.pipeline.config import (
    DEMOS_REPO,
    MODES,
    STAGE_OUTPUTS,
    STAGES,
    SUITES,
    PipelineConfig,
    Scale,
    Suite,
    eval_start_seed,
    load_suite,
)
from lerobot_rl2.pipeline.runner import Pipeline

__all__ = ["DEMOS_REPO", "MODES", "STAGES", "STAGE_OUTPUTS", "SUITES", "Pipeline", "PipelineConfig", "Scale", "Suite",
           "eval_start_seed", "load_suite"]  # fmt: skip

"""The ``eval`` stage (lerobot-eval for every mode x task x seed, on test seeds, after the run's choices are written)
and the ``report`` stage (episode records, then ``rl2-report``)."""

from __future__ import annotations

import json

from lerobot_rl2.pipeline.config import STAGES
from lerobot_rl2.pipeline.runner import Pipeline


def evaluate(pipe: Pipeline) -> None:
    s = pipe.s
    fingerprints = pipe.eval_fingerprints()
    runs = []
    for mode, task, seed in pipe.eval_runs():
        if pipe.finished_run(mode, task, seed, fingerprints[mode]):
            continue
        out, start = pipe.eval_dir(mode, task, seed), pipe.blocks.test_start(seed)
        argv = pipe.eval_argv(pipe.final_ckpt, mode, task, s.eval_episodes, start, out)
        runs.append((argv, out, start, fingerprints[mode]))
    pipe.write_run_info()  # the choices, before any test seed is read
    pipe.evaluate_runs("eval", runs, pipe.final_ckpt, block="test")


def report(pipe: Pipeline) -> None:
    """The episode records of every eval run (``episodes.jsonl``) and the stage times (``stages.json``), then
    ``rl2-report`` on the records."""
    from lerobot_rl2.evidence.records import run_records, write_episodes
    from lerobot_rl2.evidence.report import write_report

    records, fingerprints = [], pipe.eval_fingerprints()
    for mode, task, seed in pipe.eval_runs():
        if pipe.finished_run(mode, task, seed, fingerprints[mode]):  # this size, checkpoint and start seed
            split = "in_domain" if task in pipe.s.in_domain else "ood"
            records += run_records(pipe.eval_dir(mode, task, seed), suite=pipe.cfg.suite, scale=pipe.cfg.scale,
                                   task=task, split=split, mode=mode, seed_block="test", seed=seed)  # fmt: skip
    if not records:
        raise RuntimeError(f"no finished eval run in {pipe.out / 'eval'}: run the eval stage first "
                           "(rl2-pipeline --stages='[eval,report]')")  # fmt: skip
    if not (pipe.out / "run.json").is_file():
        pipe.write_run_info()
    write_episodes(records, pipe.out / "episodes.jsonl")
    seconds = {st: json.loads(pipe.done_file(st).read_text())["seconds"] for st in STAGES
               if pipe.done_file(st).is_file()}  # fmt: skip
    (pipe.out / "stages.json").write_text(json.dumps({"seconds": seconds, "jobs": pipe.jobs}, indent=2) + "\n")
    print(write_report(pipe.out / "episodes.jsonl").read_text())

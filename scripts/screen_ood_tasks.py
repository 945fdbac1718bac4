"""The OOD screen of a pipeline run: the base alone (``vanilla``) on every candidate OOD task, on validation seeds.

Which OOD tasks a run's table holds is a choice, so it is made on validation seeds, by the rule in
:mod:`lerobot_rl2.evidence.screen` (fixed before the screen runs): a candidate is kept when the base solves it
partly. Candidates: every PiperX task of the sim's ``unseen_object``, ``ood_prompt`` and ``shift`` splits; the run's
in-domain tasks are screened beside them for reference. The episodes start at env seed
``validation start + SCREEN_OFFSET`` (the alpha stage's runs start at the validation block's start).

    .venv/bin/python scripts/screen_ood_tasks.py --output_dir=<run> [--scale=small_strong] [--episodes=20] \\
        [--tasks=cube_in_toolbox_ood_prompt,tape_in_toolbox] [--jobs=2]

Writes ``<run>/ood_screen/``: one lerobot-eval run per task, ``episodes.jsonl`` and ``screen.md``. A finished run of
the same checkpoint, start seed and episode count is kept, so an interrupted screen resumes where it stopped.
``--from_episodes=<dir>/episodes.jsonl`` writes ``<dir>/screen.md`` again from the records alone. ``--verifier=critic``
runs the steering head's checkpoint, its candidates ranked by its critic, in ``<run>/ood_screen_critic/`` instead.

``--pilot_modes=rephrase,compose_always`` then runs those modes on the kept tasks (or on ``--pilot_tasks``, screened
ones), ``--pilot_episodes`` each from the same seeds (``compose_adaptive`` with the run's detector and α, so after
its alpha stage), and writes ``<run>/ood_screen/pilot/``: their records with the screen's paired ``vanilla``
episodes and ``rl2-report``'s page of them, every mode compared with the last pilot mode
(``rl2-report --episodes=<run>/ood_screen/pilot/episodes.jsonl --reference=compose_always`` writes it again).
``--pilot_args='--policy.sampling.compose_weight=0.25' --pilot_name=w025`` runs the pilot modes with those
``--policy.*`` arguments too, into ``<run>/ood_screen/pilot_w025/``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot_rl2.evidence.records import run_records, write_episodes
from lerobot_rl2.evidence.report import write_report
from lerobot_rl2.evidence.screen import kept_tasks, screen_table
from lerobot_rl2.pipeline.config import PipelineConfig
from lerobot_rl2.pipeline.fingerprints import finished_overall
from lerobot_rl2.pipeline.runner import Pipeline, recorded_run
from lerobot_rl2.sim.tasks import TASKS

SCREEN_OFFSET = 200_000_000  # from the validation block's start: seeds no alpha-stage run reaches
CANDIDATE_SPLITS = ("unseen_object", "ood_prompt", "shift")


def candidates() -> list[str]:
    """The sim's OOD candidates, in the sim's order."""
    return [name for name, t in TASKS.items() if t.split in CANDIDATE_SPLITS]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--output_dir", default=None, help="a pipeline run (rl2-pipeline --output_dir) with its checkpoint")
    ap.add_argument("--scale", default=None, help="the run's scale (default: the one its stages ran at)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes per task")
    ap.add_argument("--tasks", default=None, help="comma-separated OOD candidates (default: the sim's)")
    ap.add_argument("--jobs", type=int, default=None, help="lerobot-eval runs at a time (default: the pipeline's)")
    ap.add_argument("--pilot_modes", default=None, help="comma-separated modes to run on the kept tasks, e.g. "
                    "rephrase,compose_always (paired with the screen's vanilla episodes)")  # fmt: skip
    ap.add_argument("--pilot_episodes", type=int, default=50, help="episodes per kept task and pilot mode")
    ap.add_argument("--pilot_tasks", default=None, help="comma-separated screened tasks the pilot runs instead of the "
                    "kept ones (e.g. a run's own eval tasks, in-domain ones too)")  # fmt: skip
    ap.add_argument("--pilot_args", default=None, help="space-separated --policy.* arguments the pilot modes run "
                    "with, e.g. '--policy.sampling.compose_weight=0.25' (needs --pilot_name)")  # fmt: skip
    ap.add_argument("--pilot_name", default=None, help="with --pilot_args: the pilot is written to "
                    "<run>/ood_screen/pilot_<name>/")  # fmt: skip
    ap.add_argument("--verifier", default="contrastive", help="the run's verifier (rl2-pipeline --verifier): critic "
                    "screens and pilots the steering head's checkpoint, ranked by its critic, in "
                    "<run>/ood_screen_critic")  # fmt: skip
    ap.add_argument("--from_episodes", default=None, help="only write screen.md beside this episodes file")
    args = ap.parse_args()
    if args.from_episodes:
        print(write_screen(Path(args.from_episodes)))
        return
    if min(args.episodes, args.pilot_episodes) < 1 or (args.pilot_modes and args.pilot_episodes > args.episodes):
        raise SystemExit(f"--episodes={args.episodes}, --pilot_episodes={args.pilot_episodes}: give positive numbers, "
                         "the pilot's no more than the screen's (its episodes pair with the screen's)")  # fmt: skip
    if not args.output_dir:
        raise SystemExit("give --output_dir=<run> (a pipeline run), or --from_episodes=<episodes.jsonl>")
    made = recorded_run(Path(args.output_dir))
    pipe = Pipeline(PipelineConfig(output_dir=args.output_dir, scale=args.scale or (made[1] if made else None),
                                   suite="piperx", jobs=args.jobs, verifier=args.verifier))  # fmt: skip
    try:
        pipe.check_same_scale()
    except ValueError as e:
        raise SystemExit(str(e)) from None
    ckpt = pipe.verified_ckpt  # no mode run here uses the detector, so no need of the later stages
    if not (ckpt / "config.json").is_file():
        raise SystemExit(f"{ckpt} holds no rl2 checkpoint: run the pipeline up to its verifier stage first "
                         f"(rl2-pipeline --scale={pipe.cfg.scale} --output_dir={args.output_dir})")  # fmt: skip
    ood = args.tasks.split(",") if args.tasks else candidates()
    unknown = [t for t in ood if t not in TASKS]
    if unknown:
        raise SystemExit(f"--tasks names {unknown}, not PiperX tasks; choose from {list(TASKS)}")
    tasks = [*pipe.s.in_domain, *[t for t in ood if t not in pipe.s.in_domain]]
    named = pilot_tasks(args.pilot_tasks, tasks) if args.pilot_tasks else None  # refused before any episode runs
    extra, pilot_dir = pilot_args(args.pilot_args, args.pilot_name)
    out = pipe.out / ("ood_screen" if args.verifier == "contrastive" else f"ood_screen_{args.verifier}")
    records = _evaluate(pipe, ckpt, "vanilla", tasks, args.episodes, out)
    print(write_screen(write_episodes(records, out / "episodes.jsonl")))
    if args.pilot_modes:
        kept = named or kept_tasks(records)
        pilot = [r for r in records if r["task"] in kept and r["episode_index"] < args.pilot_episodes]
        for mode in args.pilot_modes.split(","):
            pilot += _evaluate(pipe, _pilot_ckpt(pipe, mode), mode, kept, args.pilot_episodes, out / pilot_dir / mode,
                               extra)  # fmt: skip
        episodes = write_episodes(pilot, out / pilot_dir / "episodes.jsonl")
        print(write_report(episodes, reference=args.pilot_modes.split(",")[-1]).read_text())


def pilot_tasks(named: str, screened: list[str]) -> list[str]:
    """``--pilot_tasks``: each must be screened (an in-domain task, or one of ``--tasks``), so that its pilot episodes
    pair with the screen's ``vanilla`` ones."""
    tasks = named.split(",")
    unscreened = [t for t in tasks if t not in screened]
    if unscreened:
        raise SystemExit(f"--pilot_tasks names {unscreened}, which this screen does not run; screen them too "
                         f"(--tasks=...), or choose from {screened}")  # fmt: skip
    return tasks


def pilot_args(given: str | None, name: str | None) -> tuple[tuple[str, ...], str]:
    """``--pilot_args`` / ``--pilot_name``: the extra ``--policy.*`` arguments of the pilot's runs and the folder
    under ``ood_screen/`` they are written to (``pilot`` without them, so that their runs never mix)."""
    if not given:
        if name:
            raise SystemExit(f"--pilot_name={name} names a pilot with --pilot_args: give both, or neither")
        return (), "pilot"
    extra = tuple(given.split())
    bad = [a for a in extra if not a.startswith("--policy.") or "=" not in a]
    if bad:
        raise SystemExit(f"--pilot_args has {bad}: give --policy.<field>=<value> arguments only")
    if not name or not name.replace("_", "").isalnum():
        raise SystemExit(f"--pilot_args needs --pilot_name=<letters, digits, _> for its folder (got {name!r})")
    return extra, f"pilot_{name}"


def _pilot_ckpt(pipe: Pipeline, mode: str) -> Path:
    """The checkpoint a pilot mode runs: ``compose_adaptive`` needs the alpha stage's (its detector, bands and α),
    every other mode the verifier stage's."""
    if mode != "compose_adaptive":
        return pipe.verified_ckpt
    if pipe.detector_problem:
        raise SystemExit(f"{pipe.out}: its detector stage trained no detector ({pipe.detector_problem})")
    if not pipe.done_file("alpha").is_file():
        raise SystemExit(f"--pilot_modes=compose_adaptive runs the detector and α of {pipe.out}, and its alpha stage "
                         f"has not run: rl2-pipeline --scale={pipe.cfg.scale} --output_dir={pipe.out} "
                         "--stages='[detector,alpha]' first")  # fmt: skip
    return pipe.final_ckpt


def _evaluate(pipe: Pipeline, ckpt: Path, mode: str, tasks: list[str], episodes: int, out: Path,
              extra: tuple[str, ...] = ()) -> list[dict]:  # fmt: skip
    """``mode`` on ``tasks`` from the screen's start seed (runs finished with this checkpoint kept), with the extra
    ``--policy.*`` arguments ``extra``: the records."""
    start = pipe.blocks.validation[0] + SCREEN_OFFSET
    fingerprint = pipe.ckpt_fingerprint(ckpt, mode)
    runs = [(pipe.eval_argv(ckpt, mode, task, episodes, start, out / task, extra=extra), out / task, start,
             fingerprint)
            for task in tasks if finished_overall(out / task, fingerprint, start, episodes) is None]  # fmt: skip
    if runs:
        pipe.evaluate_runs("ood_screen", runs, ckpt, block="validation")
    return [r for task in tasks for r in run_records(
        out / task, suite="piperx", scale=pipe.cfg.scale, task=task, mode=mode, seed_block="validation", seed=0,
        split="in_domain" if task in pipe.s.in_domain else "ood")]  # fmt: skip


def write_screen(episodes: Path) -> str:
    """``screen.md`` beside ``episodes`` from the records alone (each task's category: its split in the sim)."""
    report = screen_table(episodes, {name: t.split for name, t in TASKS.items()})
    (episodes.parent / "screen.md").write_text(report)
    return report


if __name__ == "__main__":
    main()

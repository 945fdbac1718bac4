"""The pipeline's one job runner: commands several at a time (:func:`run_commands`), and ``lerobot-eval`` runs in
worker processes that import LeRobot once (:func:`run_lerobot_evals`: the eval and alpha stages).

On CPU one evaluation keeps about one core busy (most of it is MuJoCo's software rendering of both cameras), so
``jobs`` worker processes finish a stage in about ``1 / jobs`` of the time (two evaluations side by side on 2 cores:
16 and 17 s each, against 17 s for one alone). Every run gets :data:`RUN_THREADS` torch threads, whatever ``jobs``
and the machine's cores: float reductions depend on the thread count, so a run's result does not depend on ``jobs``,
on which worker made it or on what ran beside it (lerobot-eval seeds torch and the envs from ``--seed``).

Each worker imports torch and LeRobot once and then runs ``lerobot-eval`` exactly as its console script does (same
parser, plugin loading, ``eval_main``); its output goes to the stage's log. Workers are spawned, so they import the
calling script's main module: a script that runs the pipeline (or :func:`run_lerobot_evals`) with ``jobs`` > 1 must
keep its top level under ``if __name__ == "__main__":``, as console scripts do.
"""

from __future__ import annotations

import multiprocessing
import os
import shlex
import sys
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm


def default_jobs() -> int:
    """Runs at a time when none is given: one per CPU core, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


RUN_THREADS = 1  # torch threads of every evaluation and rollout collection, whatever --jobs and the cores


EPISODE_LENGTHS = "episode_lengths.json"  # written next to lerobot-eval's eval_info.json


def log_header(argv: Sequence[str], event: str = "started") -> str:
    """The lines a stage log gets before a command's output: the time (UTC) of ``event`` (``started``, or ``queued``
    for runs written to the log before the first of them starts) and the command. A stage run again appends to its
    log, so the last header is the last run's."""
    from datetime import UTC, datetime

    at = datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    return f"\n# {event} {at}\n$ {shlex.join(argv)}\n"


def run_lerobot_eval(argv: list[str], environ: dict[str, str] | None = None) -> None:
    """``lerobot-eval`` exactly as its console script runs it, in this process (with ``environ`` added to its
    environment while it runs): the pipeline runs dozens of evaluations and each fresh process would re-import torch
    and LeRobot. The length of every episode (env steps up to and including its first done, which LeRobot computes
    and drops) is written to ``<--output_dir>/`` :data:`EPISODE_LENGTHS`, in episode order, for the episode records
    (:mod:`lerobot_rl2.evidence.records`)."""
    import json
    from unittest import mock

    from lerobot.scripts import lerobot_eval

    lengths: list[int] = []
    lerobot_rollout = lerobot_eval.rollout

    def rollout(*args, **kwargs) -> dict:
        data = lerobot_rollout(*args, **kwargs)
        done = data["done"].bool()
        lengths.extend(int(d.int().argmax()) + 1 if d.any() else d.numel() for d in done)
        return data

    with (mock.patch.object(sys, "argv", argv), mock.patch.object(lerobot_eval, "rollout", rollout),
          mock.patch.dict(os.environ, environ or {})):  # fmt: skip
        lerobot_eval.main()
    out = next((a.split("=", 1)[1] for a in argv if a.startswith("--output_dir=")), None)
    episodes = next((int(a.split("=", 1)[1]) for a in argv if a.startswith("--eval.n_episodes=")), len(lengths))
    if out is not None:
        (Path(out) / EPISODE_LENGTHS).write_text(json.dumps(lengths[:episodes]))


def _init_worker(log: str, threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)  # this worker's prints, logs and progress bars go to the stage log
    os.dup2(fd, 2)
    os.close(fd)


def run_lerobot_evals(argvs: Sequence[list[str]], jobs: int, log: Path, desc: str,
                      environ: dict[str, str] | None = None) -> Iterator[int]:  # fmt: skip
    """Run every ``lerobot-eval`` argv (``environ`` added to its environment), yielding its index once it has
    finished. ``jobs`` 1: one after another in this process; more: that many at a time in worker processes (spawned:
    no forked torch or EGL state), writing to ``log``. The first failure stops the rest and is raised with its
    command."""
    if not argvs:
        return
    if jobs <= 1:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(RUN_THREADS)
        try:
            for i, argv in enumerate(tqdm(argvs, desc=desc, unit="run")):
                run_lerobot_eval(argv, environ)
                yield i
        finally:
            torch.set_num_threads(threads)
        return
    workers = min(jobs, len(argvs))
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(str(log), RUN_THREADS))  # fmt: skip
    try:
        futures = {pool.submit(run_lerobot_eval, argv, environ): i for i, argv in enumerate(argvs)}
        for future in tqdm(as_completed(futures), total=len(futures), desc=f"{desc} ({workers} at a time)",
                           unit="run"):  # fmt: skip
            i = futures[future]
            try:
                future.result()
            except BaseException as e:  # lerobot-eval may exit with SystemExit
                raise RuntimeError(f"`{shlex.join(argvs[i])}` failed ({e!r}); its output is in {log}") from e
            yield i
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def run_commands(argvs: Sequence[list[str]], jobs: int, log: Path, env: dict[str, str], what: str) -> None:
    """Run commands (executables with their arguments) ``jobs`` at a time in subprocesses with ``env``; their outputs
    are appended to ``log`` command by command, in the order given. The first failure is raised with its command and
    the last lines of its output (``what`` names the caller)."""
    import subprocess
    from concurrent.futures import ThreadPoolExecutor

    jobs = min(jobs, len(argvs))
    parts = [log if jobs == 1 else log.with_name(f"{log.stem}.part{i}.log") for i in range(len(argvs))]

    def run(i: int) -> int:
        with parts[i].open("a") as f:
            f.write(log_header([Path(argvs[i][0]).name, *argvs[i][1:]]))
            f.flush()
            return subprocess.run(argvs[i], stdout=f, stderr=subprocess.STDOUT, env=env).returncode

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        codes = list(pool.map(run, range(len(argvs))))
    failed = next((i for i, code in enumerate(codes) if code != 0), None)
    tail = parts[failed].read_text().splitlines()[-25:] if failed is not None else []
    if jobs > 1:
        with log.open("a") as f:
            for part in parts:
                f.write(part.read_text())
                part.unlink()
    if failed is not None:
        cmd = shlex.join([Path(argvs[failed][0]).name, *argvs[failed][1:]])
        raise RuntimeError(f"{what} failed: `{cmd}` exited {codes[failed]}; last lines of its output (in {log}):\n"
                           + "\n".join(tail))  # fmt: skip

"""Episode records: one JSON line per evaluated episode (``episodes.jsonl``), the only input of ``rl2-report``.

A record holds the suite, scale, task, split (``in_domain`` / ``ood``), mode, seed block, eval seed, the run's start
seed, the episode's index and env seed, its success and length (env steps), the first replanning step at which the
detector flagged it (``compose_adaptive``; None if never, or another mode) and the checkpoint fingerprint. They are
made from a finished ``lerobot-eval`` run directory: LeRobot's ``eval_info.json`` (success, seed per episode), the
lengths :func:`lerobot_rl2.pipeline.jobs.run_lerobot_eval` writes beside it, the rl2 telemetry (``telemetry/``) and the
pipeline's ``rl2_checkpoint.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lerobot_rl2.pipeline.jobs import EPISODE_LENGTHS

FIELDS: dict[str, type | tuple[type, ...]] = {
    "suite": str, "scale": str, "task": str, "split": str, "mode": str, "seed_block": str, "seed": int,
    "start_seed": int, "episode_index": int, "env_seed": int, "success": bool, "length": int,
    "first_flagged_step": (int, type(None)), "fingerprint": str,
}  # fmt: skip
SPLITS = ("in_domain", "ood")


class RecordError(ValueError):
    """An episodes file or an eval run directory that cannot give records."""


def episode_steps(telemetry: Path, lengths: list[int], n_action_steps: int) -> list[list[dict[str, Any]]]:
    """The telemetry lines (``telemetry.jsonl``) of each episode's replanning steps, in step order, without the steps
    that start after its end (``lengths``: env steps per episode), where lerobot-eval steps a finished env until its
    batch is done. Episodes are numbered batch after batch, env after env, as lerobot-eval numbers them."""
    steps: dict[int, dict[int, list[dict[str, Any]]]] = {}
    with telemetry.open() as f:
        for line in f:
            t = json.loads(line)
            steps.setdefault(t["episode_batch"], {}).setdefault(t["env"], []).append(t)
    episodes = [steps[batch][env] for batch in sorted(steps) for env in sorted(steps[batch])]
    return [[t for t in ep if t["step"] * n_action_steps < length]
            for ep, length in zip(episodes, lengths, strict=False)]  # fmt: skip


def first_flagged_steps(telemetry: Path, lengths: list[int], n_action_steps: int) -> list[int | None]:
    """Per episode, the first replanning step inside it whose branch was ``compose`` (the detector flagged it)."""
    return [next((t["step"] for t in ep if t["branch"] == "compose"), None)
            for ep in episode_steps(telemetry, lengths, n_action_steps)]  # fmt: skip


def run_n_action_steps(run: Path) -> int:
    """The actions a finished eval run's checkpoint executes per replanning step (its ``rl2_checkpoint.json``)."""
    made = json.loads((run / "rl2_checkpoint.json").read_text())
    return json.loads((Path(made["path"]) / "config.json").read_text())["n_action_steps"]


def run_records(run: Path, **meta: Any) -> list[dict[str, Any]]:
    """The records of one finished eval run in ``run``; ``meta`` gives suite, scale, task, split, mode, seed_block
    and seed."""
    paths = {name: run / name for name in ("eval_info.json", EPISODE_LENGTHS, "rl2_checkpoint.json")}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise RecordError(f"{run} is not a finished eval run of the pipeline: {missing} missing (run its eval stage "
                          "again: rl2-pipeline --stages='[eval,report]')")  # fmt: skip
    successes = episode_successes(json.loads(paths["eval_info.json"].read_text()), run)
    lengths = json.loads(paths[EPISODE_LENGTHS].read_text())
    made = json.loads(paths["rl2_checkpoint.json"].read_text())
    if len(lengths) != len(successes):
        raise RecordError(f"{run}: {len(successes)} episodes in eval_info.json but {len(lengths)} lengths")
    flagged: list[int | None] = [None] * len(successes)
    telemetry = run / "telemetry" / "telemetry.jsonl"
    if meta["mode"] == "compose_adaptive":
        if not telemetry.is_file():
            raise RecordError(f"{run}: a compose_adaptive run without {telemetry} (rerun it with the pipeline)")
        flagged = first_flagged_steps(telemetry, lengths, run_n_action_steps(run))
    start = made["start_seed"]  # lerobot-eval resets episode i with --seed + i
    return [{**meta, "start_seed": start, "episode_index": i, "env_seed": start + i, "success": ok,
             "length": int(lengths[i]), "first_flagged_step": flagged[i], "fingerprint": made["fingerprint"]}
            for i, ok in enumerate(successes)]  # fmt: skip


def episode_successes(info: dict[str, Any], run: Path) -> list[bool]:
    """Per episode, in order, the success lerobot-eval 0.6 writes to ``eval_info.json`` (``per_task[k]["metrics"]
    ["successes"]``; one task per pipeline run)."""
    tasks = info.get("per_task")
    if not isinstance(tasks, list) or len(tasks) != 1 or "successes" not in tasks[0].get("metrics", {}):
        raise RecordError(f"{run}/eval_info.json: expected one task's per_task metrics with 'successes' (lerobot-eval "
                          "0.6 writes them); is it an eval run of one task?")  # fmt: skip
    return [bool(x) for x in tasks[0]["metrics"]["successes"]]


def write_episodes(records: list[dict[str, Any]], path: Path) -> Path:
    """Write ``records`` as JSON lines, keys in :data:`FIELDS` order (atomically: a crash leaves the old file)."""
    for r in records:
        _check(r, f"record {r.get('task')}/{r.get('mode')}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps({k: r[k] for k in FIELDS}) + "\n" for r in records))
    tmp.replace(path)
    return path


def load_episodes(path: Path) -> list[dict[str, Any]]:
    """The records of an episodes file, each checked (fields, types, split, one record per episode)."""
    if not path.is_file():
        raise RecordError(f"{path}: no such episodes file (the pipeline's report stage writes <output_dir>/"
                          "episodes.jsonl)")  # fmt: skip
    records, seen = [], set()
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            raise RecordError(f"{path}:{n}: not JSON ({e.msg})") from None
        _check(r, f"{path}:{n}")
        key = (r["suite"], r["scale"], r["task"], r["mode"], r["seed"], r["episode_index"])
        if key in seen:
            raise RecordError(f"{path}:{n}: episode {key} is recorded twice")
        seen.add(key)
        records.append(r)
    if not records:
        raise RecordError(f"{path}: holds no episodes")
    return records


def _check(r: Any, where: str) -> None:
    if not isinstance(r, dict):
        raise RecordError(f"{where}: a record is a JSON object, got {type(r).__name__}")
    missing = [k for k in FIELDS if k not in r]
    if missing:
        raise RecordError(f"{where}: missing fields {missing}")
    for k, kind in FIELDS.items():
        # bool is an int in Python: an int field must not hold true/false, nor success 0/1
        bad = isinstance(r[k], bool) != (kind is bool) if r[k] is not None else False
        if bad or not isinstance(r[k], kind):
            raise RecordError(f"{where}: field {k}={r[k]!r} should be {getattr(kind, '__name__', kind)}")
    if r["split"] not in SPLITS:
        raise RecordError(f"{where}: split {r['split']!r} is not one of {list(SPLITS)}")

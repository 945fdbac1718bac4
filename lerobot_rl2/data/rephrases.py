"""Instruction rephrases (``--policy.rephrases_path``): a YAML or JSON file mapping each instruction to a
list of rephrasings. The prompts of a replanning step are the current instruction (the previous step's
winner) followed by the other rephrases of the episode's task. Also the reworded-tasks files of
``rl2-collect-rollouts --reworded_tasks`` (env tasks told another instruction)."""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_rl2.configs import TableNotFoundError, resolve_table


class RephraseError(ValueError):
    """A missing or malformed rephrases file, or a task it does not cover."""


def load_rephrases(path: str | Path) -> dict[str, list[str]]:
    """Read and validate ``{instruction: [rephrase, ...]}`` (keys matched case- and space-insensitively)."""
    try:
        p = resolve_table(path, "--policy.rephrases_path")
    except TableNotFoundError as e:
        raise RephraseError(str(e)) from None
    text = p.read_text()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:
        raise RephraseError(f"{p} is not valid {'YAML' if p.suffix in ('.yaml', '.yml') else 'JSON'}: {e}") from e
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and isinstance(v, list) and all(isinstance(x, str) for x in v) for k, v in data.items()
    ):
        raise RephraseError(f"{p} must map each instruction (a string) to a list of rephrases (strings)")
    return {_key(k): [k, *[x for x in v if x != k]] for k, v in data.items()}


def phrasings(table: dict[str, list[str]], instruction: str) -> list[str]:
    """``instruction`` followed by its phrasings in ``table`` (a :func:`load_rephrases` result), in file order;
    just ``[instruction]`` when the table does not cover it."""
    return [instruction, *table.get(_key(instruction), [instruction])[1:]]


def reworded(instructions: dict[str, str], table: dict[str, list[str]], suffix: str) -> dict[str, tuple[str, str]]:
    """Each task of ``{task: instruction}`` once per other wording of its instruction in ``table``, as
    ``{<task>_<suffix><k>: (task, wording)}``; a task without any is an error."""
    out = {}
    for name, instruction in instructions.items():
        others = phrasings(table, instruction)[1:]
        if not others:
            raise RephraseError(f"the rephrases table has no rephrases of task {name!r} ({instruction!r}): add them "
                                "to --rephrases_path")  # fmt: skip
        out |= {f"{name}_{suffix}{k}": (name, w) for k, w in enumerate(others, 1)}
    return out


def _key(s: str) -> str:
    return " ".join(s.lower().split()).rstrip(".")


def shared_wordings(a: list[str], b: list[str]) -> list[str]:
    """The wordings of ``a`` that ``b`` holds too (matched case- and space-insensitively, as table keys are)."""
    keys = {_key(x) for x in b}
    return [x for x in a if _key(x) in keys]


def prompts_for(rephrases: dict[str, list[str]] | None, task: str, current: str, n: int) -> list[str]:
    """``n`` prompts for ``task``: ``current`` first, then the task's other phrasings in file order."""
    if n == 1:
        return [current]
    if rephrases is None or _key(task) not in rephrases:
        known = sorted(rephrases or {})[:5]
        raise RephraseError(
            f"no rephrases for task {task!r} in --policy.rephrases_path (it covers e.g. {known}); add it, "
            "or use --policy.sampling.num_prompts=1."
        )
    options = [x for x in rephrases[_key(task)] if x != current]
    if len(options) < n - 1:
        raise RephraseError(
            f"task {task!r} has {len(options)} rephrases besides the current prompt, {n - 1} are needed; add more "
            f"or lower --policy.sampling.num_prompts to {len(options) + 1}."
        )
    return [current, *options[: n - 1]]


def load_reworded_tasks(path: str | Path) -> dict[str, tuple[str, str]]:
    """``{name: {task: <env task>, instruction: <text>}}`` from a YAML file (``rl2-collect-rollouts --reworded_tasks``)
    as ``{name: (env task, instruction)}``."""
    import yaml

    data = yaml.safe_load(resolve_table(path, "--reworded_tasks").read_text()) or {}
    bad = [k for k, v in data.items() if not (isinstance(v, dict) and {"task", "instruction"} <= set(v))]
    if bad:
        raise RephraseError(f"{path}: entries {bad} need a `task` (the env task) and an `instruction`")
    return {k: (str(v["task"]), str(v["instruction"])) for k, v in data.items()}


def save_reworded_tasks(reworded: dict[str, tuple[str, str]], path: str | Path) -> Path:
    """Write what :func:`load_reworded_tasks` reads back."""
    import yaml

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump({k: {"task": t, "instruction": i} for k, (t, i) in reworded.items()}, sort_keys=False))
    return p

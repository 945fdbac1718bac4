"""Which wordings a run's detector and α may see: the unseen-wording tables are refused when they hold a wording
the base was trained on or a mode is evaluated with (they would leak the test prompts), and runs under reworded
instructions get rephrases of their own."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lerobot_rl2.pipeline.runner import Pipeline


def unseen_wordings(pipe: Pipeline, path: str, tasks: list[str], task_file: str | None = None) -> dict[str, list[str]]:
    """A table of unseen wordings (``--detector_wordings_path`` / ``--alpha_wordings_path``), refused if one of
    them is a wording the base was trained on or a mode is evaluated with (the instruction of an evaluated task
    or of ``tasks``, from ``task_file``, or one of their rephrases), or, for the alpha stage's, a detector
    wording."""
    from lerobot_rl2.data.rephrases import load_rephrases, shared_wordings

    wordings = load_rephrases(path)
    known = known_wordings(pipe, tasks, task_file)
    if path == pipe.cfg.alpha_wordings_path and pipe.cfg.detector_wordings_path:
        known += [w for ws in load_rephrases(pipe.cfg.detector_wordings_path).values() for w in ws[1:]]
    clash = shared_wordings([w for ws in wordings.values() for w in ws[1:]], known)
    if clash:
        raise ValueError(f"{path}: {clash} are not unseen wordings (trained on, evaluated, rephrases of an "
                         "evaluated instruction, or, for the alpha stage, the detector's); they would leak the "
                         "test prompts into the detector or its α. Remove them from that file.")  # fmt: skip
    return wordings


def known_wordings(pipe: Pipeline, tasks: tuple[str, ...] | list[str] = (), task_file: str | None = None) -> list[str]:
    """The wordings the base was trained on (``--instructions_path``) and every phrasing (the instruction and its
    rephrases) of the evaluated tasks and of ``tasks`` (from ``task_file``): what the detector's unseen data must
    not hold."""
    from lerobot_rl2.data.rephrases import load_rephrases, phrasings

    rephrases = load_rephrases(pipe.cfg.rephrases_path)
    known = [p for ps in load_rephrases(pipe.cfg.instructions_path).values() for p in ps] if (
        pipe.cfg.instructions_path) else []  # fmt: skip
    for task in [*pipe.s.in_domain, *pipe.s.ood]:
        known += phrasings(rephrases, pipe.instruction(task))
    for task in tasks:
        known += phrasings(rephrases, pipe.instruction(task, task_file))
    return known


def wording_rephrases(pipe: Pipeline, tables: list[str], path: Path) -> Path:
    """The deployment's rephrases table plus, for each wording in ``tables`` (rows: an instruction, then other
    wordings of it), the row's other wordings as its rephrases (what an LLM would give for a prompt the table
    does not know), written to ``path``: for runs under reworded instructions in a mode that samples prompts."""
    import yaml

    from lerobot_rl2.data.rephrases import load_rephrases

    table = {ps[0]: ps[1:] for ps in load_rephrases(pipe.cfg.rephrases_path).values()}
    for t in tables:
        for ps in load_rephrases(t).values():
            for w in ps[1:]:
                table.setdefault(w, [o for o in ps[1:] if o != w])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(table, sort_keys=False, allow_unicode=True))
    return path

"""Tables shipped with the package (package data, found through :mod:`importlib.resources`, so they resolve
from a wheel as from a clone): rephrases, training phrasings, unseen wordings, task files and each suite's seed
blocks. ``README.md`` beside them says what each is for.

On the command line, ``rl2:<file name>`` names one of them wherever a table path is taken
(``--policy.rephrases_path=rl2:rephrases_piperx.yaml``, ``--env.task_file=rl2:piperx_detector_smoke_tasks.yaml``,
``--instructions_path=...``, ``--reworded_tasks=...``): a checkpoint that records such a name loads on any machine.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

BUNDLED_PREFIX = "rl2:"


class TableNotFoundError(FileNotFoundError):
    """A table path that does not exist, or an ``rl2:`` name the package does not ship."""


def bundled_names() -> list[str]:
    """The file names of the shipped tables (``rl2:<name>`` refers to each)."""
    return sorted(p.name for p in resources.files(__name__).iterdir() if p.name.endswith((".yaml", ".yml")))


def bundled(name: str) -> Path:
    """The path of the shipped table ``name`` (a file name from :func:`bundled_names`)."""
    entry = resources.files(__name__).joinpath(name)
    if not entry.is_file():
        raise TableNotFoundError(f"the package ships no table {name!r}; shipped: {', '.join(bundled_names())}")
    return Path(str(entry))


def resolve_table(path: str | Path, flag: str) -> Path:
    """``path`` as a file: ``rl2:<name>`` is a shipped table, anything else a path that must exist.

    ``flag`` names the option the path came from, for the error (``--policy.rephrases_path``)."""
    text = str(path)
    if text.startswith(BUNDLED_PREFIX):
        try:
            return bundled(text[len(BUNDLED_PREFIX) :])
        except TableNotFoundError as e:
            raise TableNotFoundError(f"{flag}={text!r}: {e}") from None
    p = Path(text).expanduser()
    if not p.is_file():
        hint = f"; the package's own tables are named rl2:<file>, e.g. {BUNDLED_PREFIX}{p.name}" if (
            p.name in bundled_names()) else ""  # fmt: skip
        raise TableNotFoundError(f"{flag}={text!r} does not exist (no such file){hint}")
    return p

"""The ``rl2-*`` console scripts. Importing this package, as each of them does, sets up their process:

- the plugin's LeRobot patches (the dataset query, the Meta-World fix, a one-line codec warning:
  :mod:`lerobot_rl2.patches`): these commands ask for them;
- one clear line for a bad input: an error this project raises on purpose (a ``ValueError``,
  ``FileNotFoundError``, ``KeyError`` or ``RuntimeError`` from its own code, also when draccus wraps it while parsing
  the command line) ends the command with ``<command>: error: <message>`` instead of a traceback
  (``RL2_TRACEBACK=1`` shows the traceback).
"""

import os
import sys
import traceback
from pathlib import Path

from lerobot_rl2 import patches as _patches

_patches.install(*_patches.PATCHES)

PACKAGE_DIR = str(Path(__file__).resolve().parents[1])
USER_ERRORS = (ValueError, FileNotFoundError, KeyError, RuntimeError)


def _raised_here(exc: BaseException) -> bool:
    """Whether ``exc`` was raised by a ``raise`` in this package's code (its innermost frame is ours)."""
    frames = traceback.extract_tb(exc.__traceback__)
    return bool(frames) and frames[-1].filename.startswith(PACKAGE_DIR)


def user_error(exc: BaseException) -> BaseException | None:
    """The deliberate error behind ``exc`` (itself, or what a draccus parsing error wraps), or None for a bug."""
    seen = exc
    while seen is not None:
        if isinstance(seen, USER_ERRORS) and _raised_here(seen):
            return seen
        if type(seen).__module__.startswith("draccus") and seen.__cause__ is None and seen.__context__ is None:
            return seen  # draccus's own message (an unknown option, a value of the wrong type)
        seen = seen.__cause__ or seen.__context__
    return None


def _excepthook(kind: type[BaseException], exc: BaseException, tb: object) -> None:
    error = None if os.environ.get("RL2_TRACEBACK") == "1" else user_error(exc)
    if error is None:
        sys.__excepthook__(kind, exc, tb)
        return
    message = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
    command = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "rl2"
    print(f"{command}: error: {message}\n(RL2_TRACEBACK=1 shows the traceback)", file=sys.stderr)


sys.excepthook = _excepthook

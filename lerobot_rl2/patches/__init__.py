"""What this plugin changes in LeRobot, and when: never on import alone.

Importing the plugin (LeRobot does, for every policy, once it is installed) registers ``--policy.type=rl2``,
``--env.type=piperx`` and ``--robot.type=piperx`` and nothing else. Two changes to LeRobot exist, each installed
only where this project asks for it:

- ``dataset_query`` (:mod:`lerobot_rl2.patches.dataset_query`): LeRobotDataset delta queries read a one-column view, and
  a dataset that fits in memory decoded is read once into tensors (the same items, several times faster);
- ``metaworld`` (:func:`lerobot_rl2.sim.metaworld.install_compat`): ``--env.type=metaworld`` runs on MuJoCo 4;
- ``quiet_codecs``: on a machine where torchcodec cannot load FFmpeg, LeRobot's warning (which carries every
  loader traceback, ~60 lines, at the start of each command) becomes one line saying what it affects and what to
  install.

They are installed by this project's console scripts (``rl2-*``: importing :mod:`lerobot_rl2.scripts`), by an
:class:`~lerobot_rl2.modeling_rl2.RL2Policy` (the dataset query, for ``lerobot-train --policy.type=rl2``), and in
any process started with ``LEROBOT_RL2_PATCHES=dataset_query,metaworld`` (or one of them): ``rl2-pipeline`` sets it
for the LeRobot commands it runs (the base's ``lerobot-train``, ``lerobot-eval`` on Meta-World); set it yourself to
run ``lerobot-eval --env.type=metaworld`` on MuJoCo 4.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable

ENV = "LEROBOT_RL2_PATCHES"


def _dataset_query() -> bool:
    from lerobot_rl2.patches.dataset_query import install

    return install()


def _metaworld() -> bool:
    from lerobot_rl2.sim.metaworld import install_compat

    install_compat()
    return True


CODEC_WARNING = "'torchcodec' is installed but cannot be loaded"
CODEC_LINE = ("torchcodec cannot load FFmpeg's libraries on this machine: LeRobot decodes videos with pyav instead "
              "(slower; datasets of images are not affected). Install FFmpeg 4-7 (e.g. `apt install ffmpeg`) to use "
              "torchcodec.")  # fmt: skip


class _OneLineCodecWarning(logging.Filter):
    """LeRobot's torchcodec warning as :data:`CODEC_LINE`, once per process."""

    said = False

    def filter(self, record: logging.LogRecord) -> bool:
        if CODEC_WARNING not in record.getMessage():
            return True
        record.msg, record.args = CODEC_LINE, ()
        first, self.said = not self.said, True
        return first


def _quiet_codecs() -> bool:
    log = logging.getLogger("lerobot.utils.import_utils")
    if not any(isinstance(f, _OneLineCodecWarning) for f in log.filters):
        log.addFilter(_OneLineCodecWarning())
    return True


PATCHES: dict[str, Callable[[], bool]] = {"dataset_query": _dataset_query, "metaworld": _metaworld,
                                          "quiet_codecs": _quiet_codecs}  # fmt: skip


def install(*names: str) -> list[str]:
    """Install the named changes (none named: nothing); returns those installed."""
    unknown = [n for n in names if n not in PATCHES]
    if unknown:
        raise ValueError(f"unknown LeRobot patches {unknown}: this plugin has {sorted(PATCHES)}")
    return [n for n in names if PATCHES[n]()]


def requested() -> list[str]:
    """The changes ``LEROBOT_RL2_PATCHES`` names (comma-separated; unset or empty: none)."""
    names = [n.strip() for n in os.environ.get(ENV, "").split(",") if n.strip()]
    unknown = [n for n in names if n not in PATCHES]
    if unknown:
        raise ValueError(f"{ENV}={os.environ[ENV]!r} names {unknown}; give a comma-separated subset of "
                         f"{sorted(PATCHES)}, or unset it")  # fmt: skip
    return names


def env_requesting(*names: str) -> dict[str, str]:
    """``os.environ`` plus ``LEROBOT_RL2_PATCHES`` naming ``names`` (default: all): for a LeRobot subprocess."""
    return {**os.environ, ENV: ",".join(names or PATCHES)}

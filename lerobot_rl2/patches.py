"""What this plugin changes in LeRobot, and when: never on import alone.

Importing the plugin (LeRobot does, for every policy, once it is installed) registers ``--policy.type=rl2``,
``--env.type=piperx`` and ``--robot.type=piperx`` and nothing else. Two changes to LeRobot exist, each installed
only where this project asks for it:

- ``dataset_query`` (:mod:`lerobot_rl2.dataset_query`): LeRobotDataset delta queries read a one-column view (the
  same tensors, ~6x faster items);
- ``metaworld`` (:func:`lerobot_rl2.metaworld.install_compat`): ``--env.type=metaworld`` runs on MuJoCo 4.

They are installed by this project's console scripts (``rl2-*``: importing :mod:`lerobot_rl2.scripts`), by an
:class:`~lerobot_rl2.modeling_rl2.RL2Policy` (the dataset query, for ``lerobot-train --policy.type=rl2``), and in
any process started with ``LEROBOT_RL2_PATCHES=dataset_query,metaworld`` (or one of them): ``rl2-pipeline`` sets it
for the LeRobot commands it runs (the base's ``lerobot-train``, ``lerobot-eval`` on Meta-World); set it yourself to
run ``lerobot-eval --env.type=metaworld`` on MuJoCo 4.
"""

from __future__ import annotations

import os
from collections.abc import Callable

ENV = "LEROBOT_RL2_PATCHES"


def _dataset_query() -> bool:
    from .dataset_query import install

    return install()


def _metaworld() -> bool:
    from .metaworld import install_compat

    install_compat()
    return True


PATCHES: dict[str, Callable[[], bool]] = {"dataset_query": _dataset_query, "metaworld": _metaworld}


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

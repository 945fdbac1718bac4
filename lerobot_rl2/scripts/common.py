"""What the rl2-* scripts share: ``--policy.path`` pointing at an rl2 checkpoint *or* at a base VLA."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def rl2_config_from_path(path: str, overrides: list[str] | None = None) -> Any:
    """An :class:`RL2Config` for ``--policy.path=<path>`` with ``--policy.*`` overrides: the saved one for an rl2
    checkpoint, or a fresh one wrapping ``path`` as the frozen base (``vanilla`` = the base VLA alone)."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_rl2 import RL2Config

    overrides = list(overrides or [])
    saved = PreTrainedConfig.from_pretrained(path)
    if saved.type == "rl2":
        cfg = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
        cfg.pretrained_path = Path(path)
        return cfg
    cfg = draccus.parse(config_class=RL2Config, args=[f"--base_policy_path={path}", "--push_to_hub=false", *overrides])
    cfg.pretrained_path = None
    return cfg


def load_rl2_policy(cfg: Any) -> Any:
    """The policy for a config from :func:`rl2_config_from_path` (heads loaded for a checkpoint)."""
    from lerobot_rl2 import RL2Policy

    if cfg.pretrained_path is not None:
        return RL2Policy.from_pretrained(cfg.pretrained_path, config=cfg)
    return RL2Policy(cfg)


def policy_path_from_cli(field: str = "policy") -> tuple[str | None, list[str]]:
    """``--policy.path`` and the other ``--policy.*`` arguments of this process's command line."""
    from lerobot.configs import parser

    return parser.get_path_arg(field), parser.get_cli_overrides(field) or []


def run_cli(config_class: type, run: Any) -> Any:
    """Parse this process's command line into ``config_class`` with LeRobot's parser (``--policy.path`` handling,
    plugin loading) and call ``run(cfg)``; rl2 and piperx are registered first."""
    from lerobot.configs import parser
    from lerobot.utils.import_utils import register_third_party_plugins

    import lerobot_rl2  # noqa: F401 - registers rl2 and piperx

    def entry(cfg):
        return run(cfg)

    entry.__annotations__ = {"cfg": config_class}  # parser.wrap reads the config class from the annotation
    register_third_party_plugins()
    return parser.wrap()(entry)()


def open_dataset(repo_id: str, root: str | Path | None, root_flag: str) -> Any:
    """``LeRobotDataset(repo_id, root=root)``, with a local ``root`` checked first: one that does not exist, is not a
    dataset or was left half written is reported as such (LeRobot would go to the Hub and report being offline)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_rl2.recording import check_resumable

    if root is not None:
        path = Path(root).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"{root_flag}={root} does not exist: give the folder of a local LeRobotDataset "
                                    "(the one that holds meta/info.json)")  # fmt: skip
        if not (path / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"{root_flag}={root} is not a LeRobotDataset: it has no meta/info.json")
        check_resumable(path)
    return LeRobotDataset(repo_id, root=root)

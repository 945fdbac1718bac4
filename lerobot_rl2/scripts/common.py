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
    saved = _read_config(path)
    if saved.type == "rl2":
        cfg = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
        cfg.pretrained_path = Path(path)
        return cfg
    cfg = draccus.parse(config_class=RL2Config, args=[f"--base_policy_path={path}", "--push_to_hub=false", *overrides])
    cfg.pretrained_path = None
    return cfg


def _read_config(path: str) -> Any:
    """``PreTrainedConfig.from_pretrained(path)``; a checkpoint of the earlier layout (learned state in its config)
    is named, with the command that converts it."""
    import json

    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_rl2.heads.calibration import CONVERT_HINT, CalibrationError, legacy_fields

    try:
        return PreTrainedConfig.from_pretrained(path)
    except Exception:
        config_file = Path(path) / "config.json"
        old = legacy_fields(json.loads(config_file.read_text())) if config_file.is_file() else []
        if old:
            raise CalibrationError(f"{config_file} holds learned state in its config ({', '.join(old)}), the layout "
                                   f"before rl2_state.json: {CONVERT_HINT.replace('<checkpoint dir>', str(path))}"
                                   ) from None  # fmt: skip
        raise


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

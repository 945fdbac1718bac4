"""``rl2-convert-checkpoint``: move an earlier rl2 checkpoint's learned state into ``rl2_state.json``.

Checkpoints written before the state file held their detector bands in ``model.safetensors``
(``detector_bands``) and their chosen α and verifier status in ``config.json``; today's config holds
hyperparameters only, and LeRobot refuses those fields. This rewrites the checkpoint in place, keeping every band
and choice::

    rl2-convert-checkpoint --path=outputs/rl2_detector/pretrained_model
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import draccus


@dataclass
class ConvertCheckpointConfig:
    path: str = ""  # an rl2 checkpoint folder (the one holding config.json and model.safetensors)


def run(cfg: ConvertCheckpointConfig) -> str:
    from lerobot_rl2.heads.calibration import convert_legacy_checkpoint

    path = Path(cfg.path)
    if not (path / "config.json").is_file():
        raise SystemExit(f"rl2-convert-checkpoint: --path={cfg.path!r} holds no config.json: give an rl2 checkpoint "
                         "folder (…/pretrained_model)")  # fmt: skip
    state = convert_legacy_checkpoint(path)
    if state is None:
        return f"{path} already has the current layout: nothing to convert"
    bands = "no detector bands" if state.detector is None else (
        f"bands of {len(state.detector.bands)} instructions at α {state.detector.alphas}")  # fmt: skip
    return f"converted {path}: {bands}, contrastive verifier {state.contrastive_verifier} -> rl2_state.json"


def main() -> None:
    print(run(draccus.parse(ConvertCheckpointConfig)))


if __name__ == "__main__":
    main()

"""``rl2-make-tiny-base``: write a tiny, randomly initialised pi0 / pi05 / smolvla / openvla base VLA to a directory.

Offline stand-ins with LeRobot's own classes (see :mod:`lerobot_rl2.bases.tiny`), for trying the plugin
without downloading a real VLA::

    rl2-make-tiny-base --kind=pi0 --output_dir=outputs/tiny_pi0
    lerobot-eval --policy.type=rl2 --policy.base_policy_path=outputs/tiny_pi0 ...

``--kind=openvla`` writes a tiny autoregressive Llava with OpenVLA-style ``norm_stats`` for the sim's arm
(the last 256 token ids are action bins), the offline stand-in for ``openvla/openvla-7b``.
"""

from __future__ import annotations

from dataclasses import dataclass

import draccus

from lerobot_rl2.bases.tiny import SUPPORTED_KINDS, default_features, make_tiny_base, make_tiny_openvla


@dataclass
class MakeTinyBaseConfig:
    kind: str = "pi0"  # pi0 | pi05 | smolvla | openvla
    output_dir: str = "outputs/tiny_base"
    state_dim: int = 7
    action_dim: int = 7
    cameras: tuple[str, ...] = ("front", "wrist")
    image_size: int = 32
    chunk_size: int = 10
    num_steps: int = 4
    seed: int = 0


def main() -> None:
    cfg = draccus.parse(MakeTinyBaseConfig)
    if cfg.kind == "openvla":
        path = make_tiny_openvla(cfg.output_dir, image_size=cfg.image_size, seed=cfg.seed)
        print(f"tiny openvla base written to {path}")
        return
    if cfg.kind not in SUPPORTED_KINDS:
        raise SystemExit(f"--kind must be one of {(*SUPPORTED_KINDS, 'openvla')}, got {cfg.kind!r}")
    inputs, outputs = default_features(cfg.state_dim, cfg.action_dim, tuple(cfg.cameras), (cfg.image_size,) * 2)
    path = make_tiny_base(
        cfg.kind,
        cfg.output_dir,
        input_features=inputs,
        output_features=outputs,
        chunk_size=cfg.chunk_size,
        num_steps=cfg.num_steps,
        seed=cfg.seed,
    )
    print(f"tiny {cfg.kind} base written to {path}")


if __name__ == "__main__":
    main()

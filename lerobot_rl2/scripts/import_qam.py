"""``rl2-import-qam``: turn the official RL² QAM release (a pickled Flax agent + flags.json) into an rl2
checkpoint directory that ``lerobot-eval --policy.path=...`` and ``lerobot-train --policy.path=...`` load.

    rl2-import-qam --pickle=rl2_vla_qam_bridge_500k.pkl --flags=flags.json \\
        --base_policy_path=<the pi0 the latents came from> --output_dir=outputs/rl2_qam_bridge

The base's latent size (with ``--latent.*``) must equal the checkpoint's observation size.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from lerobot_rl2.configuration_rl2 import LatentConfig


@dataclass
class ImportQAMConfig:
    pickle: str = ""
    flags: str | None = None
    base_policy_path: str = ""
    base_policy_revision: str | None = None
    output_dir: str = ""
    latent: LatentConfig = field(default_factory=LatentConfig)
    device: str = "cpu"


def run(cfg: ImportQAMConfig) -> Path:
    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
    from lerobot_rl2.heads.networks import UPDATE_COUNTERS
    from lerobot_rl2.heads.qam_import import convert_qam_params, find_params, infer_steering_config, load_qam_pickle

    for name in ("pickle", "base_policy_path", "output_dir"):
        if not getattr(cfg, name):
            raise SystemExit(f"rl2-import-qam: --{name} is required")
    params = find_params(load_qam_pickle(cfg.pickle))
    if not params:
        raise SystemExit(f"{cfg.pickle} does not look like a QAM agent (no modules_critic / modules_actor_fast)")
    flags = json.loads(Path(cfg.flags).read_text()) if cfg.flags else None
    steering, obs_dim = infer_steering_config(params, flags)
    policy = RL2Policy(
        RL2Config(
            base_policy_path=cfg.base_policy_path,
            base_policy_revision=cfg.base_policy_revision,
            steering=steering,
            latent=cfg.latent,
            device=cfg.device,
            push_to_hub=False,
        )
    )
    if policy.steering.obs_dim != obs_dim:
        raise SystemExit(
            f"The QAM checkpoint expects {obs_dim}-d latents, but {cfg.base_policy_path} with --latent.* gives "
            f"{policy.steering.obs_dim}-d. Use the base (and latent aggregation) the head was trained on."
        )
    missing, unexpected = policy.steering.load_state_dict(convert_qam_params(params), strict=False)
    if unexpected or set(missing) - set(UPDATE_COUNTERS):  # every network converted, nothing left over
        raise ValueError(f"the QAM parameters do not map onto the steering head: missing {missing}, unexpected "
                         f"{unexpected}")  # fmt: skip
    out = Path(cfg.output_dir)
    policy.save_pretrained(out)
    pre, post = make_rl2_pre_post_processors(policy.config)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    print(f"rl2 checkpoint with the imported QAM head: {out}")
    return out


def main() -> None:
    run(draccus.parse(ImportQAMConfig))


if __name__ == "__main__":
    main()

"""``rl2-merge-latents``: put ``rl2-extract-latents`` outputs together in one dataset, to train the steering head on
the demos and the base's own rollouts at once::

    rl2-collect-rollouts --policy.path=<base VLA> --env.type=piperx --tasks='[cube_in_toolbox,carrot_on_plate]' \\
        --keep_images=true --like=data/demos --root=data/rollouts
    rl2-extract-latents --repo_id=local/rollouts --root=data/rollouts --base_policy_path=<base VLA> \\
        --output_dir=data/rollouts_latents --keep_images=false
    rl2-merge-latents --inputs='[data/demos_latents,data/rollouts_latents]' --output_dir=data/mixed_latents
    lerobot-train --policy.type=rl2 --dataset.repo_id=local/mixed_latents --dataset.root=data/mixed_latents ...

The rollouts' rewards follow the demos' convention with their success labels (a failed rollout is never terminal), so
the critic sees failures that expert demos cannot show it. See
:mod:`lerobot_rl2.data.merging`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import draccus


@dataclass
class MergeLatentsConfig:
    inputs: list[str] = field(default_factory=list)  # rl2-extract-latents output dirs, in the order to keep
    output_dir: str = ""
    output_repo_id: str = "local/rl2_merged_latents"


def run(cfg: MergeLatentsConfig) -> Path:
    from lerobot_rl2.data.inputs import check_writable
    from lerobot_rl2.data.merging import merge_latent_datasets

    if not cfg.output_dir:
        raise SystemExit("rl2-merge-latents: give --output_dir=<folder for the merged dataset>")
    check_writable(cfg.output_dir, "--output_dir")
    try:
        return merge_latent_datasets([Path(p) for p in cfg.inputs], Path(cfg.output_dir), cfg.output_repo_id)
    except ValueError as e:
        raise SystemExit(f"rl2-merge-latents: {e}") from None


def main() -> None:
    out = run(draccus.parse(MergeLatentsConfig))
    print(f"merged rl2 latents: {out}")


if __name__ == "__main__":
    main()

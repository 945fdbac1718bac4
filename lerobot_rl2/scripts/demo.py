"""``rl2-demo``: what the plugin can do today, end to end and offline.

For each tiny base (pi0, pi0.5, SmolVLA — LeRobot's own classes, built locally), it writes the base
checkpoint, wraps it in an ``rl2`` policy, runs ``select_action`` on a batch, saves the rl2 checkpoint,
reloads it through LeRobot's factory exactly as ``lerobot-eval --policy.path`` would, checks the actions
match, and prints a table. (Becomes the full RL² pipeline as the remaining stages land.)
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import torch
from tqdm import tqdm

from lerobot_rl2.bases.tiny import SUPPORTED_KINDS


@dataclass
class DemoConfig:
    output_dir: str = "outputs/demo"
    batch_size: int = 4


def main() -> None:
    cfg = draccus.parse(DemoConfig)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
    from lerobot_rl2.bases.tiny import make_tiny_base

    out = Path(cfg.output_dir)
    rows = []
    for kind in tqdm(SUPPORTED_KINDS, desc="tiny bases"):
        t0 = time.perf_counter()
        base_dir = make_tiny_base(kind, out / "bases" / kind)
        policy = RL2Policy(RL2Config(base_policy_path=str(base_dir), device="cpu", push_to_hub=False))
        pre, post = make_rl2_pre_post_processors(policy.config)
        b = cfg.batch_size
        g = torch.Generator().manual_seed(0)
        batch = {
            "observation.images.front": torch.rand(b, 3, 32, 32, generator=g),
            "observation.images.wrist": torch.rand(b, 3, 32, 32, generator=g),
            "observation.state": torch.randn(b, 7, generator=g),
            "task": ["put the red cube in the toolbox"] * b,
        }
        bc = policy.base.config
        noise = torch.randn(b, bc.chunk_size, bc.max_action_dim, generator=g)
        t1 = time.perf_counter()
        with torch.inference_mode():
            a = post(policy.select_action(pre(dict(batch)), noise=noise))
        t_act = time.perf_counter() - t1
        rl2_dir = out / "rl2" / kind
        policy.save_pretrained(rl2_dir)
        pre.save_pretrained(rl2_dir)
        post.save_pretrained(rl2_dir)
        # reload the way lerobot-rollout --policy.path does: type from config.json, class from the registry
        loaded_cfg = PreTrainedConfig.from_pretrained(rl2_dir)
        reloaded = get_policy_class(loaded_cfg.type).from_pretrained(rl2_dir, config=loaded_cfg)
        pre2, post2 = make_pre_post_processors(loaded_cfg, pretrained_path=str(rl2_dir))
        with torch.inference_mode():
            a2 = post2(reloaded.select_action(pre2(dict(batch)), noise=noise))
        n_base = sum(p.numel() for p in policy.base.parameters())
        size = (rl2_dir / "model.safetensors").stat().st_size
        rows.append((kind, type(policy.base).__name__, n_base, size, t_act * 1e3, float((a - a2).abs().max())))
        tqdm.write(f"{kind}: done in {time.perf_counter() - t0:.1f}s")
    print()
    print(
        f"| base | class | base params | rl2 model.safetensors (bytes) | select_action B={cfg.batch_size} (ms) "
        "| reload max abs diff |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:,} | {r[3]} | {r[4]:.1f} | {r[5]:.1e} |")
    bad = [r[0] for r in rows if r[5] != 0.0]
    if bad:
        raise SystemExit(f"reloaded rl2 policies disagree for: {bad}")
    print(f"\nrl2 checkpoints in {out / 'rl2'}; try: lerobot-eval --policy.path={out / 'rl2' / 'pi0'} ...")


if __name__ == "__main__":
    main()

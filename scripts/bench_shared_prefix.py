"""Benchmark: N = P x S candidates with a shared prefix (one per prompt) vs naive repetition.

Runs both side by side on a pi0-proportioned base (real pi0 widths, few layers: see
``lerobot_rl2.bases.tiny.pi0_proportioned_spec``), checks they agree, and prints the ratio.

    .venv/bin/python scripts/bench_shared_prefix.py --prompts 8 --samples 5 --depth 2 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_rl2.bases.flow import CandidateSampler
from lerobot_rl2.bases.tiny import (
    build_tiny_policy,
    default_features,
    pi0_proportioned_spec,
    tiny_pi_sizes,
    unit_stats,
)

PROMPTS = [
    "put the red cube in the toolbox",
    "place the red block into the toolbox",
    "move the red cube to the toolbox",
    "pick up the red cube and drop it in the toolbox",
    "grab the cube and put it inside the toolbox",
    "the red cube goes into the toolbox",
    "lift the red cube and place it in the tool box",
    "store the red cube in the toolbox",
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", default="pi0", choices=["pi0", "pi05"])
    ap.add_argument("--prompts", type=int, default=8)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--depth", type=int, default=2, help="layers per transformer (pi0 has 18)")
    ap.add_argument("--image", type=int, default=224)
    ap.add_argument("--cameras", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()

    torch.set_grad_enabled(False)
    work = tempfile.mkdtemp()
    spec = pi0_proportioned_spec(args.kind, depth=args.depth)
    cams = ("front", "wrist", "side")[: args.cameras]
    inputs, outputs = default_features(7, 7, cams, (args.image, args.image))
    t0 = time.perf_counter()
    policy, _ = build_tiny_policy(
        args.kind, work, spec=spec, input_features=inputs, output_features=outputs, chunk_size=50, num_steps=10,
        device=args.device, tokenizer_max_length=48,
    )  # fmt: skip
    policy.eval()
    with tiny_pi_sizes(spec, tokenizer_dir=f"{work}/tokenizer"):
        pre, post = make_pre_post_processors(policy.config, dataset_stats=unit_stats({**inputs, **outputs}))
    n_params = sum(p.numel() for p in policy.parameters())
    print(f"{args.kind}-proportioned base: {n_params / 1e6:.0f} M params, built in {time.perf_counter() - t0:.0f}s, "
          f"device {args.device}, {args.cameras} camera(s) {args.image}px, chunk 50, 10 flow steps")  # fmt: skip

    sampler = CandidateSampler(policy, pre, post)
    p, s = args.prompts, args.samples
    prompts = [(PROMPTS * ((p // len(PROMPTS)) + 1))[:p]]
    g = torch.Generator().manual_seed(0)
    batch = {f"observation.images.{c}": torch.rand(1, 3, args.image, args.image, generator=g) for c in cams}
    batch["observation.state"] = torch.randn(1, 7, generator=g)
    batch["task"] = [prompts[0][0]]
    noise = torch.randn(p * s, 50, policy.config.max_action_dim, generator=g).to(args.device)

    def sync():
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    def shared():
        return sampler.sample(batch, prompts, s, noise=noise, return_latents=False).actions_norm.reshape(p * s, 50, 7)

    def naive():
        rows = {k: v.repeat_interleave(p * s, 0) for k, v in batch.items() if k != "task"}
        rows["task"] = [pr for pr in prompts[0] for _ in range(s)]
        return policy.predict_action_chunk(pre(rows), noise=noise)

    times = {"shared prefix": [], "naive": []}
    outs = {}
    for _ in range(args.repeats):
        for name, fn in (("shared prefix", shared), ("naive", naive)):
            sync()
            t = time.perf_counter()
            outs[name] = fn()
            sync()
            times[name].append(time.perf_counter() - t)
    diff = (outs["shared prefix"] - outs["naive"]).abs().max().item()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"\nN = {p} prompts x {s} samples = {p * s} candidates, median of {args.repeats}:")
    print("| method | seconds per decision |")
    print("|---|---|")
    for k, v in med.items():
        print(f"| {k} | {v:.3f} |")
    print(f"\nspeed-up (naive / shared): {med['naive'] / med['shared prefix']:.2f}x   max |diff| = {diff:.2e}")


if __name__ == "__main__":
    main()

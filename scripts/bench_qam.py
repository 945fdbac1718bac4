"""Benchmark: QAM training steps/s at the paper's sizes, on this machine.

Batch 256, width 512 (4 layers), K = 10 critics, latent 1024, H·A = 28 (pi0: 4 steps x 7 dims), 10 flow steps.
One step = critic TD + BC flow + adjoint matching losses, backward, Adam, EMA updates.

    .venv/bin/python scripts/bench_qam.py --steps 20
"""

from __future__ import annotations

import argparse
import time

import torch

from lerobot_rl2.configuration_rl2 import SteeringConfig
from lerobot_rl2.heads.networks import SteeringBatch
from lerobot_rl2.heads.qam import SteeringHead


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--latent", type=int, default=1024)
    ap.add_argument("--critics", type=int, default=10)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()

    cfg = SteeringConfig(hidden_dim=args.width, num_critics=args.critics)
    head = SteeringHead(cfg, obs_dim=args.latent).to(args.device)
    opt = torch.optim.Adam([p for p in head.parameters() if p.requires_grad], lr=cfg.lr)
    n_params = sum(p.numel() for p in head.parameters() if p.requires_grad)
    b, d = args.batch, cfg.horizon * cfg.action_dims

    def batch() -> SteeringBatch:
        dev = args.device
        return SteeringBatch(torch.randn(b, args.latent, device=dev), torch.randn(b, d, device=dev),
                             -torch.rand(b, device=dev), torch.randn(b, args.latent, device=dev),
                             torch.ones(b, device=dev))  # fmt: skip

    def step(sb: SteeringBatch) -> None:
        loss, _ = head.compute_losses(sb)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), cfg.grad_clip_norm)
        opt.step()
        head.update_targets()

    for _ in range(args.warmup):
        step(batch())
    data = [batch() for _ in range(args.steps)]
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    for sb in data:
        step(sb)
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t) / args.steps
    print(
        f"QAM head: {n_params / 1e6:.1f} M trainable params, batch {b}, width {args.width}x4, "
        f"{args.critics} critics, latent {args.latent}, H*A {d}, 10 flow steps, device {args.device}, "
        f"{torch.get_num_threads()} threads"
    )
    print(f"{1 / dt:.2f} training steps/s ({dt * 1e3:.0f} ms/step, mean of {args.steps})")


if __name__ == "__main__":
    main()

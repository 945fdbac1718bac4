"""Benchmark: incremental detector step time at t = 500 vs t = 1 (goal ratio <= 1.2), side by side with
RL2-VLA's way (re-running the LSTM over the whole history every step).

    .venv/bin/python scripts/bench_detector.py --latent 1024 --hidden 256 --repeats 200
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from lerobot_rl2.heads.detector import LSTMDetector


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--latent", type=int, default=1024)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    torch.set_grad_enabled(False)
    det = LSTMDetector(args.latent, args.hidden).eval()
    seq = torch.randn(1, args.horizon, args.latent)

    def timed(fn) -> float:
        ts = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return statistics.median(ts)

    def at_step(t: int) -> float:
        det.reset()
        for i in range(t - 1):
            det.step(seq[:, i])
        state = det._state

        def one() -> None:
            det._state = state
            det.step(seq[:, t - 1])

        return timed(one)

    inc1, inc500 = at_step(1), at_step(args.horizon)
    full1 = timed(lambda: det(seq[:, :1]))
    full500 = timed(lambda: det(seq[:, : args.horizon]))
    print(f"LSTM detector, latent {args.latent}, hidden {args.hidden}, median of {args.repeats}, "
          f"{torch.get_num_threads()} threads")  # fmt: skip
    print(f"| method | step at t=1 (ms) | step at t={args.horizon} (ms) | ratio |")
    print("|---|---|---|---|")
    print(f"| incremental (rl2) | {inc1 * 1e3:.3f} | {inc500 * 1e3:.3f} | {inc500 / inc1:.2f} |")
    print(f"| full history (RL2-VLA) | {full1 * 1e3:.3f} | {full500 * 1e3:.3f} | {full500 / full1:.1f} |")


if __name__ == "__main__":
    main()

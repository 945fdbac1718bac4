"""Benchmark: per-step overhead of ``compose_adaptive`` over ``rephrase`` (goal <= 1.05x), side by side.

Both run P x S candidates with shared prefixes on a pi0-proportioned base (real widths, few layers).
``compose_adaptive`` additionally runs the detector and the band check every step; with a band that does not
fire and ``--policy.sampling.adaptive_fallback=rephrase`` it does exactly rephrase's sampling, so the ratio is the
gating overhead. With the default fallback ``vanilla`` an unflagged step costs only the P probes (the base alone),
timed as ``compose_adaptive (vanilla fallback)``. ``compose_always`` (the branch taken when the band fires) is timed
too, for reference.

    .venv/bin/python scripts/bench_adaptive_overhead.py --prompts 8 --samples 5 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
from lerobot_rl2.bases.tiny import default_features, make_tiny_base, pi0_proportioned_spec
from lerobot_rl2.heads.calibration import RL2State, make_calibration

TASK = "put the red cube in the toolbox"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--prompts", type=int, default=8)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--cameras", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp())
    cams = ("front", "wrist", "side")[: args.cameras]
    inputs, outputs = default_features(7, 7, cams, (224, 224))
    base = make_tiny_base("pi0", work / "base", spec=pi0_proportioned_spec("pi0", args.depth), input_features=inputs,
                          output_features=outputs, chunk_size=50, num_steps=10, tokenizer_max_length=48)  # fmt: skip
    reph = work / "rephrases.json"
    reph.write_text(json.dumps({TASK: [f"{TASK} (variant {i})" for i in range(args.prompts)]}))
    policies = {}
    runs = {"rephrase": ("rephrase", None), "compose_adaptive": ("compose_adaptive", "rephrase"),
            "compose_adaptive (vanilla fallback)": ("compose_adaptive", "vanilla"),
            "compose_always": ("compose_always", None)}  # fmt: skip
    for name, (mode, fallback) in runs.items():
        cfg = RL2Config(base_policy_path=str(base), mode=mode, rephrases_path=str(reph), push_to_hub=False)
        cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = args.prompts, args.samples
        cfg.steering.horizon = 4
        if fallback:
            cfg.sampling.adaptive_fallback = fallback
        # compose_adaptive with a band that never fires: the fallback + gating
        never = RL2State(detector=make_calibration({"*": {0.1: np.full(100, np.inf)}}, 1)) if fallback else None
        policies[name] = RL2Policy(cfg, rl2_state=never).eval()
    pre, _ = make_rl2_pre_post_processors(policies["rephrase"].config)
    g = torch.Generator().manual_seed(0)
    raw = {f"observation.images.{c}": torch.rand(1, 3, 224, 224, generator=g) for c in cams}
    raw["observation.state"] = torch.randn(1, 7, generator=g)
    raw["task"] = [TASK]
    batch = pre(raw)
    times: dict[str, list[float]] = {m: [] for m in policies}
    for _ in range(args.repeats):
        for mode, policy in policies.items():
            policy.reset()
            torch.manual_seed(0)
            t = time.perf_counter()
            with torch.inference_mode():
                policy.predict_action_chunk(batch)
            times[mode].append(time.perf_counter() - t)
    med = {m: statistics.median(v) for m, v in times.items()}
    print(f"pi0-proportioned base (depth {args.depth}, {args.cameras} camera(s) 224px, chunk 50, 10 steps), "
          f"P={args.prompts} x S={args.samples}, median of {args.repeats}:")  # fmt: skip
    print("| mode | seconds per replanning step | ratio to rephrase |")
    print("|---|---|---|")
    for m, v in med.items():
        print(f"| {m} | {v:.3f} | {v / med['rephrase']:.3f} |")


if __name__ == "__main__":
    main()

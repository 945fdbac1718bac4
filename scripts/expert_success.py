"""Success rate of the scripted expert per task over N seeds (issue goal: >= 95 % in-domain).

.venv/bin/python scripts/expert_success.py --seeds 100
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from tqdm import tqdm

from lerobot_rl2.sim.env import PiperXEnv
from lerobot_rl2.sim.expert import ScriptedExpert, run_episode
from lerobot_rl2.sim.tasks import TASKS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--tasks", nargs="*", default=[n for n, t in TASKS.items() if t.split != "ood_prompt"])
    args = ap.parse_args()
    print("| task | split | expert success |")
    print("|---|---|---|")
    for name in args.tasks:
        env = PiperXEnv(name, image_size=32)
        expert = ScriptedExpert(seed=0)
        ok = sum(run_episode(env, expert, seed) for seed in tqdm(range(args.seeds), desc=name, leave=False))
        print(f"| {name} | {TASKS[name].split} | {ok}/{args.seeds} ({100 * ok / args.seeds:.0f} %) |")
        env.close()


if __name__ == "__main__":
    main()

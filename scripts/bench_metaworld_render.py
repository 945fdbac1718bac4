"""Benchmark: a Meta-World env step of LeRobot's env with the camera rendered every step against every k-th step
only (``LEROBOT_RL2_METAWORLD_RENDER_EVERY=k``, :class:`lerobot_rl2.sim.metaworld_env.MetaworldEnv`), side by side on
the same task, seeds and actions; checks that the frames of the steps due are the same.

    MUJOCO_GL=egl .venv/bin/python scripts/bench_metaworld_render.py --every 10 --steps 200 --repeats 3

Only the env is timed: a policy's replans (one every k steps) cost what they cost either way.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm


def episode(env, actions: np.ndarray, seed: int) -> tuple[float, list[np.ndarray]]:
    """Seconds a step, and the frames, of one episode of ``actions`` from ``seed``."""
    obs, _ = env.reset(seed=seed)
    frames, start = [obs["pixels"]], time.perf_counter()
    for a in actions:
        obs, *_ = env.step(a)
        frames.append(obs["pixels"])
    return (time.perf_counter() - start) / len(actions), frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="button-press-wall-v3")
    ap.add_argument("--every", type=int, default=10, help="k: the policy's n_action_steps")
    ap.add_argument("--steps", type=int, default=200, help="env steps an episode")
    ap.add_argument("--repeats", type=int, default=3, help="episodes of each, alternating")
    args = ap.parse_args()
    from lerobot_rl2.sim.metaworld_env import MetaworldEnv

    envs = {k: MetaworldEnv(task=args.task, obs_type="pixels_agent_pos", render_every=k) for k in (1, args.every)}
    times: dict[int, list[float]] = {k: [] for k in envs}
    for r in tqdm(range(args.repeats), desc="episodes", unit="pair"):
        actions = np.random.default_rng(r).uniform(-1, 1, (args.steps, 4)).astype(np.float32)
        out = {k: episode(env, actions, seed=r) for k, env in envs.items()}
        for k, (seconds, _) in out.items():
            times[k].append(seconds)
        every, kth = out[1][1], out[args.every][1]
        if not all(np.array_equal(kth[t], every[t - t % args.every]) for t in range(len(every))):
            raise SystemExit(f"episode {r}: a frame of a step due differs from the every-step render")
    for env in envs.values():
        env.close()
    full, lazy = (float(np.median(times[k])) for k in (1, args.every))
    print(
        f"{args.task}, {args.steps} steps x {args.repeats}: every step {full * 1e3:.1f} ms a step, every "
        f"{args.every}th {lazy * 1e3:.1f} ms a step: {full / lazy:.1f}x (frames of the steps due: identical)"
    )


if __name__ == "__main__":
    main()

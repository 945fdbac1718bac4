"""Benchmark: the reference JAX QAM's training updates/s at the sizes of ``scripts/bench_qam.py``, for the
side-by-side comparison (``scripts/bench_qam.py --reference_python=...``). Runs in a venv of its own with JAX on CPU
and a checkout of the public QAM code (https://github.com/ColinQiyangLi/qam), which it imports, never copies:

    python3.12 -m venv ../qam_venv && ../qam_venv/bin/pip install "jax[cpu]" flax distrax ml_collections \\
        tensorflow-probability
    git clone https://github.com/ColinQiyangLi/qam ../qam
    ../qam_venv/bin/python scripts/bench_qam_reference.py --qam_repo ../qam --steps 10

Its QAM agent at its defaults (4×512 flows, 4×512 layer-normed critics, 10 critics, 10 flow steps, global grad clip,
target actor) with action chunking: horizon 4 × 7 action dims = 28, latent 1024, batch 256. One update = its jitted
``update``: critic + BC flow + adjoint matching losses, gradients, Adam, target updates.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--qam_repo", required=True, help="a checkout of github.com/ColinQiyangLi/qam")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--latent", type=int, default=1024)
    ap.add_argument("--horizon", type=int, default=4)
    ap.add_argument("--action_dims", type=int, default=7)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print one JSON line (for bench_qam.py's side by side)")
    args = ap.parse_args()
    repo = Path(args.qam_repo).resolve()
    if not (repo / "agents" / "qam.py").is_file():
        raise SystemExit(f"--qam_repo={args.qam_repo}: no agents/qam.py there; clone github.com/ColinQiyangLi/qam")
    sys.path.insert(0, str(repo))  # its agent imports utils.* from its root
    import jax
    import numpy as np

    spec = importlib.util.spec_from_file_location("qam_reference_agent", repo / "agents" / "qam.py")
    qam = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(qam)
    config = qam.get_config()
    config["horizon_length"], config["action_chunking"] = args.horizon, True
    b, h, a, d = args.batch, args.horizon, args.action_dims, args.latent
    ex_obs, ex_act = np.zeros(d, np.float32), np.zeros(a, np.float32)  # unbatched examples, as its main.py
    agent = qam.QAMAgent.create(0, ex_obs, ex_act, dict(config))
    rng = np.random.default_rng(0)

    def batch() -> dict:
        return {"observations": rng.standard_normal((b, d), np.float32),
                "actions": rng.uniform(-1, 1, (b, h, a)).astype(np.float32),
                "next_observations": rng.standard_normal((b, h, d), np.float32),
                "rewards": -rng.random((b, h), np.float32), "masks": np.ones((b, h), np.float32),
                "valid": np.ones((b, h), np.float32)}  # fmt: skip

    for _ in range(args.warmup):  # the first call compiles
        agent, info = agent.update(batch())
    jax.block_until_ready(info)
    data = [batch() for _ in range(args.steps)]
    t = time.perf_counter()
    for x in data:
        agent, info = agent.update(x)
    jax.block_until_ready(info)
    dt = (time.perf_counter() - t) / args.steps
    if args.json:
        print(json.dumps({"impl": "reference (JAX)", "updates_per_s": 1 / dt, "jax": jax.__version__}))
    else:
        print(f"reference QAM (JAX {jax.__version__}, {jax.devices()[0].platform}): batch {b}, latent {d}, "
              f"H*A {h * a}: {1 / dt:.2f} updates/s ({dt * 1e3:.0f} ms/update, mean of {args.steps})")  # fmt: skip


if __name__ == "__main__":
    main()

"""Benchmark: LeRobotDataset items with an action chunk, LeRobot's own delta query vs the plugin's one-column query
(:mod:`lerobot_rl2.patches.dataset_query`), side by side on the same dataset and indices; checks the items are equal.

    .venv/bin/python scripts/bench_dataset_query.py --root outputs/rl2_small/demos --repo_id local/rl2_pipeline_demos
    .venv/bin/python scripts/bench_dataset_query.py   # a fresh 2-camera, 64 px demo set from the scripted expert
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from tqdm import tqdm

import lerobot_rl2  # noqa: F401  (installs the query)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=None, help="a LeRobotDataset folder (default: write 2 demos to a temp dir)")
    ap.add_argument("--repo_id", default="local/piperx_demos")
    ap.add_argument("--chunk", type=int, default=10, help="action frames per item (delta_timestamps)")
    ap.add_argument("--items", type=int, default=300)
    args = ap.parse_args()
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if args.root is None:
        from lerobot_rl2.scripts.make_demos import MakeDemosConfig, run

        args.root = str(Path(tempfile.mkdtemp()) / "demos")
        run(MakeDemosConfig(root=args.root, repo_id=args.repo_id, tasks=["cube_in_toolbox"], episodes_per_task=2,
                            image_size=64, use_videos=False))  # fmt: skip
    probe = LeRobotDataset(args.repo_id, root=args.root)
    delta = {"action": [i / probe.fps for i in range(args.chunk)]}
    ds = LeRobotDataset(args.repo_id, root=args.root, delta_timestamps=delta)
    indices = [i * 7919 % len(ds) for i in range(args.items)]
    ours_query = DatasetReader._query_hf_dataset

    def timed(query, desc: str) -> tuple[float, list[dict]]:
        DatasetReader._query_hf_dataset = query
        t = time.perf_counter()
        items = [ds[i] for i in tqdm(indices, desc=desc, leave=False)]
        return (time.perf_counter() - t) / len(indices) * 1e3, items

    try:
        t_lerobot, theirs = timed(DatasetReader._lerobot_query_hf_dataset, "LeRobot's query")
        t_ours, ours = timed(ours_query, "one-column query")
    finally:
        DatasetReader._query_hf_dataset = ours_query
    same = all(
        x.keys() == y.keys() and all(torch.equal(x[k], y[k]) if torch.is_tensor(x[k]) else x[k] == y[k] for k in x)
        for x, y in zip(ours, theirs, strict=True)
    )
    cams = len(probe.meta.camera_keys)
    print(f"| dataset | item (chunk {args.chunk}) LeRobot's query | one-column query | ratio | same items |")
    print("|---|---|---|---|---|")
    ratio = t_lerobot / t_ours
    print(f"| {args.root} ({cams} cameras) | {t_lerobot:.2f} ms | {t_ours:.2f} ms | {ratio:.1f}x | {same} |")


if __name__ == "__main__":
    main()

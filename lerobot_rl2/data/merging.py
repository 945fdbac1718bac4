"""Latent datasets put together: the demos' and the base's own rollouts' ``rl2-extract-latents`` outputs in one
dataset, which the steering head trains on (``rl2-merge-latents``, ``rl2-pipeline --steering_data=demos+rollouts``).

The parts must come from the same base weights and agree on :data:`MERGE_KEYS`, and LeRobot merges only datasets of
one robot type and identical columns (``rl2-collect-rollouts --like=<demos root>`` records rollouts so)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from lerobot_rl2.data.extraction import META_FILE

MERGE_KEYS = ("latent", "latent_dim", "base_action_shape", "horizon", "discount")  # from each part's META_FILE


def _check_parts(roots: list[Path]) -> tuple[list[dict], list[Any]]:
    """Each part's ``meta/rl2_latents.json`` and LeRobot metadata; ValueError naming what does not fit together."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    if len(roots) < 2:
        raise ValueError(f"give at least two rl2-extract-latents outputs to merge, not {len(roots)}")
    metas = []
    for root in roots:
        f = root / "meta" / META_FILE
        if not f.is_file():
            raise ValueError(f"{root} was not written by rl2-extract-latents (no meta/{META_FILE}): extract its "
                             "latents first")  # fmt: skip
        metas.append(json.loads(f.read_text()))
    fingerprints = [m.get("identity", {}).get("base_fingerprint") for m in metas]
    if len(set(fingerprints)) != 1 or fingerprints[0] is None:
        which = dict(zip(map(str, roots), fingerprints, strict=True))
        raise ValueError(f"the parts' latents come from different base weights (fingerprints {which}): extract "
                         "them all with the same --base_policy_path")  # fmt: skip
    for k in MERGE_KEYS:
        if any(m.get(k) != metas[0].get(k) for m in metas):
            raise ValueError(f"the parts were extracted with different {k} ({[m.get(k) for m in metas]}): extract "
                             "them with the same --latent.* / --horizon / --discount")  # fmt: skip
    lmetas = [LeRobotDatasetMetadata(f"local/part{i}", root=r) for i, r in enumerate(roots)]
    first = lmetas[0]
    for r, m in zip(roots[1:], lmetas[1:], strict=True):
        if m.robot_type != first.robot_type:
            raise ValueError(
                f"{r} is of robot type {m.robot_type!r}, {roots[0]} of {first.robot_type!r}: LeRobot "
                "merges one robot type (record rollouts with rl2-collect-rollouts --like=<demos root>)"
            )
        if m.features != first.features:
            keys = set(m.features) | set(first.features)
            diff = sorted(k for k in keys if m.features.get(k) != first.features.get(k))
            raise ValueError(f"{r} and {roots[0]} differ in the columns {diff} (record rollouts with "
                             "rl2-collect-rollouts --like=<demos root>; extract all parts with the same "
                             "--keep_images)")  # fmt: skip
    return metas, lmetas


def merge_latent_datasets(roots: list[Path], out: Path, repo_id: str) -> Path:
    """One dataset holding every frame of the ``rl2-extract-latents`` outputs ``roots``, in that order, by LeRobot's
    :func:`~lerobot.datasets.aggregate.aggregate_datasets`; its ``meta/rl2_latents.json`` records each part's.
    Written beside ``out`` and renamed at the end (an interrupted merge leaves no half dataset); a re-run with the
    same parts does nothing. ValueError says what does not fit together."""
    from lerobot.datasets.aggregate import aggregate_datasets

    from lerobot_rl2.data.inputs import dataset_fingerprint

    roots = [Path(r) for r in roots]
    metas, lmetas = _check_parts(roots)
    parts = [{"root": str(r), "fingerprint": dataset_fingerprint(r), "identity": m.get("identity"),
              "reward_source": m.get("reward_source"), "frames": lm.total_frames}
             for r, m, lm in zip(roots, metas, lmetas, strict=True)]  # fmt: skip
    # of content, not of where the parts lie: a moved run keeps its merge
    identity = {"base_fingerprint": metas[0]["identity"]["base_fingerprint"],
                "merged": [p["fingerprint"] for p in parts]}  # fmt: skip
    done = out / "meta" / META_FILE
    if done.is_file():
        if json.loads(done.read_text()).get("identity") == identity:
            return out
        raise ValueError(f"{out} holds a merge of other parts: give another output dir, or delete it to start over")
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} exists and was not written by rl2-merge-latents; choose another output dir")
    staging = out.with_name(out.name + ".merging")
    shutil.rmtree(staging, ignore_errors=True)
    aggregate_datasets([m.repo_id for m in lmetas], repo_id, roots=roots, aggr_root=staging)
    merged = {**{k: metas[0][k] for k in MERGE_KEYS}, "identity": identity, "parts": parts,
              "base_policy_path": metas[0].get("base_policy_path"), "reward_source": "per part (parts)"}  # fmt: skip
    (staging / "meta" / META_FILE).write_text(json.dumps(merged, indent=2))
    if out.exists():
        out.rmdir()
    os.replace(staging, out)
    return out

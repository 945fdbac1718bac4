"""Does a steering head's critic tell the base's failures from its successes? Its Q on held-out rollouts, per episode.

    .venv/bin/python scripts/critic_separation.py --latents=<rl2-extract-latents output of rollouts> \\
        --heads=<steering checkpoint>,<another> [--output=<file.json>]

The rollouts are an ``rl2-collect-rollouts --keep_images=true`` dataset passed through ``rl2-extract-latents`` (see
docs/policy.md): there a successful episode is the one with terminal frames (the reward convention). For every head,
Q(latent, the executed action chunk) is the critic ensemble's pessimistic value (what ``--verifier=critic`` ranks
by), at each frame whose H actions lie inside its episode. Per episode it takes Q at the first frame and Q's mean,
and prints the ROC-AUC of each with success as the positive class (0.5: no separation), and of Q at a few later
frames over the episodes that reach them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """ROC-AUC of ``scores`` with ``positive`` the positive class (scikit-learn's, as the detector's)."""
    from sklearn.metrics import roc_auc_score

    if positive.all() or not positive.any():
        raise SystemExit("the rollouts hold one outcome only: an AUC needs successes and failures")
    return float(roc_auc_score(positive.astype(int), scores))


@torch.no_grad()
def episode_q(ckpt: Path, root: Path, batch_size: int = 256) -> dict[int, list[float]]:
    """Per episode, Q of every frame whose H head actions lie inside it, in frame order."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from lerobot_rl2 import RL2Policy
    from lerobot_rl2.data.extraction import LATENT

    policy = RL2Policy.from_pretrained(ckpt).eval()
    sc = policy.config.steering
    fps = LeRobotDatasetMetadata("local/q", root=root).fps
    ds = LeRobotDataset("local/q", root=root, delta_timestamps={"action": [i / fps for i in range(sc.horizon)]})
    out: dict[int, list[float]] = {}
    for batch in torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False):
        keep = ~batch["action_is_pad"].any(dim=1)
        actions = policy._vla.normalize_actions(batch["action"].float())[:, :, : sc.action_dims]
        q = policy.steering.value(batch[LATENT].float(), actions.reshape(len(actions), -1))
        for e, v, k in zip(batch["episode_index"].tolist(), q.tolist(), keep.tolist(), strict=True):
            if k:
                out.setdefault(int(e), []).append(v)
    return out


def successes(root: Path) -> dict[int, bool]:
    """Per episode, whether it succeeded: it has terminal frames (rl2-extract-latents' convention for rollouts)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hf = LeRobotDataset("local/s", root=root).hf_dataset.with_format("numpy")
    ep, done = np.asarray(hf["episode_index"]).reshape(-1), np.asarray(hf["next.done"]).reshape(-1).astype(bool)
    return {int(e): bool(done[ep == e].any()) for e in np.unique(ep)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--latents", required=True, help="rl2-extract-latents output of rl2-collect-rollouts rollouts")
    ap.add_argument("--heads", required=True, help="comma-separated steering checkpoints (…/pretrained_model), "
                    "each optionally named: <name>=<checkpoint> (the output names it so)")  # fmt: skip
    ap.add_argument("--frames", default="0,10,20,40", help="frames at which Q's AUC is also taken, over the episodes "
                    "that reach them (a success ends its episode)")  # fmt: skip
    ap.add_argument("--output", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()
    root = Path(args.latents)
    meta = root / "meta" / "rl2_latents.json"
    if not meta.is_file() or "failed rollouts" not in json.loads(meta.read_text()).get("reward_source", ""):
        raise SystemExit(f"{root} is not rl2-extract-latents' output of rollouts: give one (see docs/policy.md)")
    label = successes(root)
    report: dict = {"heads": {}}
    for entry in args.heads.split(","):
        ckpt, name = entry.split("=", 1)[::-1] if "=" in entry else (entry, entry)
        q = episode_q(Path(ckpt), root)
        episodes = sorted(q)  # an episode shorter than H frames has no chunk inside it
        y = np.array([label[e] for e in episodes])
        report |= {"episodes": len(y), "successes": int(y.sum())}
        first = np.array([q[e][0] for e in episodes])
        mean = np.array([np.mean(q[e]) for e in episodes])
        report["heads"][name] = {
            "auc_first_frame": roc_auc(first, y),
            "auc_mean": roc_auc(mean, y),
            "q_first_success": float(first[y].mean()),
            "q_first_failure": float(first[~y].mean()),
        }
        for k in map(int, args.frames.split(",")):
            alive = [i for i, e in enumerate(episodes) if len(q[e]) > k]
            if y[alive].any() and not y[alive].all():
                qk = np.array([q[episodes[i]][k] for i in alive])
                report["heads"][name][f"auc_frame_{k}"] = {"auc": roc_auc(qk, y[alive]), "episodes": len(alive)}
        r = report["heads"][name]
        print(
            f"{name}: ROC-AUC (success positive) {r['auc_first_frame']:.3f} at the first frame, {r['auc_mean']:.3f} "
            f"of the episode's mean Q; first-frame Q {r['q_first_success']:.2f} (successes) vs "
            f"{r['q_first_failure']:.2f} (failures)"
        )
        for key, v in r.items():
            if key.startswith("auc_frame_"):
                print(
                    f"    frame {key.removeprefix('auc_frame_')}: ROC-AUC {v['auc']:.3f} over {v['episodes']} episodes"
                )
    print(f"{report['episodes']} episodes, {report['successes']} successes")
    if args.output:
        Path(args.output).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()

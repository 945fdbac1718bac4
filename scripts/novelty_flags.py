"""Which episodes does ``compose_adaptive``'s gate flag at the first replanning step: SAFE's band alone, the
first-step novelty test, and the two together? Per rollout set (in-domain, OOD), from rollouts with latents.

    .venv/bin/python scripts/novelty_flags.py --detector=<rl2-train-detector checkpoint made with --novelty_rollouts> \\
        --rollouts=in_domain=<rl2-collect-rollouts root>,ood=<root> [--bands=<the evaluated checkpoint>] \\
        [--alphas=0.05,0.1,0.2] [--output=<file.json>]

The rollouts should be ones neither calibration saw (other seeds than the detector's rollouts). For each set it
prints and writes: episodes and their success rate; the share SAFE flags at step 0 (the detector's score on the
first latent against the band the instruction runs, at the α of ``--bands``, by default the detector
checkpoint's); the share the novelty test flags at each α, over all episodes, the failed and the successful ones,
and per env task; the share either flags; and the ROC-AUC of the novelty score for telling the set's episodes from
the first set's (0.5: no separation).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def load_gate(ckpt: Path, bands: Path | None = None) -> tuple:
    """The detector checkpoint as a policy, its novelty test, and the calibration SAFE's band runs at (``bands``: a
    checkpoint of the same detector whose α choices to use; default: ``ckpt``'s)."""
    from lerobot_rl2 import RL2Policy
    from lerobot_rl2.heads.calibration import RL2State

    policy = RL2Policy.from_pretrained(ckpt).eval()
    cal = policy.rl2_state.detector
    if cal is None or cal.novelty is None:
        raise SystemExit(f"{ckpt} has no novelty test: make it with rl2-train-detector --novelty_rollouts=<in-domain>")
    return policy, cal.novelty, cal if bands is None else RL2State.load(bands).detector


def first_step_flags(gate: tuple, root: Path, alphas: list[float]) -> dict:
    """The gate's first-step decisions on every rollout of ``root`` (see the module doc), with the novelty scores;
    ``gate``: :func:`load_gate`'s."""
    from lerobot_rl2.data.rollouts import load_rollouts
    from lerobot_rl2.heads.detector_training import first_steps

    policy, novelty, cal = gate
    dc = policy.config.detector
    rollouts = load_rollouts(root)[0]
    firsts = first_steps(rollouts, dc.step_agg)
    with torch.no_grad():
        score = policy.detector(torch.from_numpy(firsts).float()[:, None])[:, 0].numpy()
    band = np.array([cal.band(r.task, per_task=dc.band == "per_task")[0] for r in rollouts])
    failed = np.array([not r.success for r in rollouts])
    tasks = np.array([r.env_task for r in rollouts])
    safe = score >= band
    out = {"episodes": len(rollouts), "success": float(1 - failed.mean()), "safe_first_step": float(safe.mean()),
           "novelty": {}, "novelty_score": novelty.score(firsts).tolist()}  # fmt: skip
    for a in alphas:
        novel = novelty.flags(firsts, novelty.check_alpha(a, "--alphas"))
        out["novelty"][str(a)] = {
            "flagged": float(novel.mean()), "flagged_failed": _share(novel, failed),
            "flagged_succeeded": _share(novel, ~failed), "either": float((novel | safe).mean()),
            "by_task": {t: _share(novel, tasks == t) for t in sorted(set(tasks))},
        }  # fmt: skip
    return out


def _share(flags: np.ndarray, where: np.ndarray) -> float | None:
    return float(flags[where].mean()) if where.any() else None


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def separation(reference: list[float], other: list[float]) -> float:
    """ROC-AUC of the novelty score with ``other``'s episodes the positive class."""
    from sklearn.metrics import roc_auc_score

    labels = np.r_[np.zeros(len(reference)), np.ones(len(other))]
    return float(roc_auc_score(labels, np.r_[reference, other]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--detector", type=Path, required=True)
    ap.add_argument("--bands", type=Path, help="the checkpoint whose α SAFE's band runs at (the run's evaluated one)")
    ap.add_argument("--rollouts", required=True, help="name=root,name=root (the first is the in-domain reference)")
    ap.add_argument("--alphas", default="0.05,0.1,0.2")
    ap.add_argument("--output", type=Path)
    args = ap.parse_args()
    sets = dict(item.split("=", 1) for item in args.rollouts.split(","))
    alphas = [float(a) for a in args.alphas.split(",")]
    gate = load_gate(args.detector, args.bands)
    result = {name: first_step_flags(gate, Path(root), alphas) for name, root in sets.items()}
    scores = {name: r.pop("novelty_score") for name, r in result.items()}
    ref = next(iter(sets))
    for name, r in result.items():
        r["separation_from_first"] = None if name == ref else separation(scores[ref], scores[name])
        cells = "  ".join(f"α={a}: {v['flagged']:.2f} (failed {_fmt(v['flagged_failed'])}, either {v['either']:.2f})"
                          for a, v in r["novelty"].items())  # fmt: skip
        print(f"{name}: {r['episodes']} episodes, success {r['success']:.2f}, SAFE at step 0 {r['safe_first_step']:.2f}"
              f"; novelty {cells}; AUC vs the first set {_fmt(r['separation_from_first'])}")  # fmt: skip
    if args.output:
        record = {"command": {"detector": "<detector>", "bands": None if args.bands is None else "<bands>",
                              "rollouts": list(sets), "alphas": alphas}, "sets": result}  # fmt: skip
        args.output.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()

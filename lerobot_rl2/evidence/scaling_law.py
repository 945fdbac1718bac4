"""The paper's test-time scaling-law study (Section IV) on a LeRobot dataset, with the oracle verifier.

1. For T dataset tuples (observation, ground-truth chunk a*, instruction), one plain base sample each gives the
   per-tuple NRMSE (paper eq. 1): ``sqrt(mean_i ((a_i − a*_i) / (max_T a_i − min_T a*_i))²)`` over the flattened
   chunk, the ranges taken over the T tuples (base actions for max, ground truth for min);
2. the top-k tuples by NRMSE form the *failure* set, the bottom-k the *success* set;
3. for every method (``repeated``, ``rephrase``, ``rbf``, ``rl``, ``concat``, ``rl2`` = compositional steering) and
   every sample count N, the oracle picks the candidate closest to a*; the mean NRMSE of the pick per set is the
   curve;
4. each curve is fitted with the exponentiated power law ``e(N) = exp(a · N^b)`` (as in RoboMonkey / Large Language
   Monkeys; a < 0, b > 0 for a decreasing error).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

METHOD_MODES = {"repeated": "repeated", "rephrase": "rephrase", "rbf": "rbf", "rl": "rl", "concat": "concat",
                "rl2": "compose_always"}  # fmt: skip


def nrmse(actions: Tensor, gt: Tensor, scale: Tensor) -> Tensor:
    """(T, chunk, A) picks vs ground truth, ``scale`` (chunk, A) ranges → (T,) NRMSE over the flattened chunk."""
    return (((actions - gt) / scale.clamp(min=1e-8)) ** 2).flatten(1).mean(1).sqrt()


def fit_exp_power_law(n: np.ndarray, e: np.ndarray) -> dict[str, float]:
    """Least-squares fit of log e = a · N^b (b on a grid, a in closed form for each b); returns a, b and R² of log e."""
    n, y = np.asarray(n, dtype=float), np.log(np.clip(np.asarray(e, dtype=float), 1e-12, None))
    best = None
    for b in np.linspace(-1.0, 1.0, 2001):
        x = n**b
        a = float(x @ y / (x @ x))
        sse = float(((y - a * x) ** 2).sum())
        if best is None or sse < best[0]:
            best = (sse, a, float(b))
    sse, a, b = best
    sst = float(((y - y.mean()) ** 2).sum())
    return {"a": a, "b": b, "r2": 1.0 - sse / sst if sst > 0 else 1.0}


def split_for(n: int, max_prompts: int) -> tuple[int, int]:
    """P prompts x S samples = n for the prompt-based methods: as many prompts as divide n, up to ``max_prompts``."""
    p = max(d for d in range(1, min(n, max_prompts) + 1) if n % d == 0)
    return p, n // p


@dataclass
class ScalingLawResult:
    base_nrmse: np.ndarray  # (T,)
    failure: list[int]
    success: list[int]
    curves: dict[str, dict[str, list[float]]]  # method -> set -> mean NRMSE per N
    fits: dict[str, dict[str, dict[str, float]]]
    samples: list[int]


@torch.no_grad()
def run_scaling_law(policy: Any, batch: dict[str, Any], samples: list[int], methods: list[str], k: int,
                    max_prompts: int = 8, seed: int = 0, progress: Any = None) -> ScalingLawResult:  # fmt: skip
    """``policy``: an RL2Policy with ``verifier.type=oracle`` and rephrases; ``batch``: T preprocessed observations
    with their ground-truth ``action`` chunks (T, chunk, A)."""
    from lerobot_rl2.data.rephrases import prompts_for

    planner, cfg = policy._planner, policy.config
    gt = batch["action"].float()
    tasks = list(batch["task"])

    def pick(mode: str, n: int) -> Tensor:
        cfg.mode = mode
        p, s = split_for(n, max_prompts) if mode in ("rephrase", "rbf", "compose_always") else (1, n)
        cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = p, s
        prompts = [prompts_for(policy._rephrases, t, t, p) for t in tasks]
        torch.manual_seed(seed)
        chosen, _, _ = planner.plan(batch, prompts, step=0)
        return chosen.float().cpu()[:, : gt.shape[1]]

    base = pick("vanilla", 1)
    scale = base.amax(0) - gt.amin(0)
    base_err = nrmse(base, gt, scale).numpy()
    order = np.argsort(base_err)
    success, failure = order[:k].tolist(), order[-k:][::-1].tolist()
    curves: dict[str, dict[str, list[float]]] = {}
    for method in methods:
        curves[method] = {"failure": [], "success": []}
        for n in samples:
            err = nrmse(pick(METHOD_MODES[method], n), gt, scale).numpy()
            curves[method]["failure"].append(float(err[failure].mean()))
            curves[method]["success"].append(float(err[success].mean()))
            if progress is not None:
                progress.update(1)
    fits = {m: {s: fit_exp_power_law(np.array(samples), np.array(c[s])) for s in c} for m, c in curves.items()}
    cfg.mode = "vanilla"
    return ScalingLawResult(base_err, failure, success, curves, fits, list(samples))


def plot_scaling_law(res: ScalingLawResult, path: Any) -> None:
    """One panel per tuple set: mean NRMSE vs N (log x) per method, with its fitted exp(a·N^b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    n = np.array(res.samples, dtype=float)
    grid = np.geomspace(n.min(), n.max(), 100)
    for ax, which in zip(axes, ("failure", "success"), strict=True):
        for i, (method, c) in enumerate(res.curves.items()):
            color = plt.cm.tab10(i)
            f = res.fits[method][which]
            ax.plot(n, c[which], "o", color=color, label=f"{method} (b={f['b']:.2f}, R²={f['r2']:.2f})")
            ax.plot(grid, np.exp(f["a"] * grid ** f["b"]), "-", color=color, alpha=0.6)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("samples N (oracle verifier)")
        ax.set_ylabel("mean NRMSE")
        ax.set_title(f"{which} tuples (k={len(res.failure)})")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table_markdown(res: ScalingLawResult) -> str:
    lines = []
    for which in ("failure", "success"):
        header = "| method | " + " | ".join(f"N={n}" for n in res.samples) + " | fit a | fit b |"
        lines += [f"### {which} tuples", "", header, "|---|" + "---:|" * (len(res.samples) + 2)]
        for m, c in res.curves.items():
            f = res.fits[m][which]
            lines.append(f"| {m} | " + " | ".join(f"{v:.4f}" for v in c[which]) + f" | {f['a']:.3f} | {f['b']:.3f} |")
        lines.append("")
    return "\n".join(lines)

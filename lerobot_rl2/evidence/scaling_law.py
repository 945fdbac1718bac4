"""The paper's test-time scaling-law study (Section IV) on a LeRobot dataset, with the oracle verifier.

1. For T dataset tuples (observation, ground-truth chunk a*, instruction), one plain base sample each gives the
   per-tuple NRMSE (paper eq. 1): ``sqrt(mean_i ((a_i − a*_i) / (max_T a_i − min_T a*_i))²)`` over the flattened
   chunk, the ranges taken over the T tuples (base actions for max, ground truth for min);
2. the top-k tuples by NRMSE form the *failure* set, the bottom-k the *success* set;
3. the curves draw their candidates from other seeds than that sample (:data:`CURVE_SEED_OFFSET`): N = 1 is a fresh
   sample, not the one that put a tuple in its set, whose error is extreme by selection;
4. for every method (``repeated``, ``rephrase``, ``rbf``, ``rl``, ``concat``, ``rl2`` = compositional steering) and
   every sample count N, the oracle picks the candidate closest to a*; the mean NRMSE of the pick per set is the
   curve;
5. each curve is fitted with the exponentiated power law ``e(N) = exp(a · N^b)`` (as in RoboMonkey / Large Language
   Monkeys; a < 0, b > 0 for a decreasing error);
6. optionally (``verifier``), the same candidates are also ranked by a deployable verifier (the checkpoint's own),
   given each tuple's executed-action history from the dataset: its curve against the oracle's is what a verifier
   leaves of the candidates' headroom.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

CURVE_SEED_OFFSET = 1_000_003  # the curves' seeds start here, past the set-choosing sample's (one seed per group)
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
    verifier: str | None = None  # the deployable verifier that also ranked the candidates, if any
    verifier_curves: dict[str, dict[str, list[float]]] | None = None  # method -> set -> mean NRMSE of its pick per N
    # ranker ("oracle" / "verifier") -> method -> set -> per N, the NRMSE of its pick at each of the set's tuples
    tuple_errors: dict[str, dict[str, dict[str, list[list[float]]]]] = field(default_factory=dict)


def result_from_json(payload: dict[str, Any]) -> ScalingLawResult:
    """A :class:`ScalingLawResult` from the ``scaling_law.json`` ``rl2-scaling-law`` wrote."""
    names = [f.name for f in fields(ScalingLawResult)]
    res = ScalingLawResult(**{k: payload[k] for k in names if k in payload})
    res.base_nrmse = np.asarray(payload["base_nrmse"])
    return res


def split_history(actions: Tensor, is_pad: Tensor, history: int) -> tuple[Tensor, Tensor, Tensor]:
    """Dataset action windows (T, history + chunk, A) starting ``history`` frames before each tuple, with LeRobot's
    ``action_is_pad`` (T, history + chunk) → the executed actions before the tuple (T, history, A), left-padded, how
    many of them lie in the tuple's episode (T,), and the ground-truth chunk (T, chunk, A)."""
    if actions.shape[1] <= history:
        raise ValueError(f"action windows of {actions.shape[1]} frames hold no chunk after a history of {history}")
    return actions[:, :history], (~is_pad[:, :history].bool()).sum(1), actions[:, history:]


def history_groups(batch: dict[str, Any]) -> list[tuple[list[int], Tensor | None]]:
    """The tuples grouped by the length of their history (``history`` / ``history_len`` in the batch), each group
    with the valid part of its history, as inference passes it (None: no executed action yet); one group of every
    tuple, without history, when the batch has none."""
    t = len(batch["task"])
    if "history_len" not in batch:
        return [(list(range(t)), None)]
    lens, hist = batch["history_len"].tolist(), batch["history"]
    groups = []
    for n in sorted(set(lens)):
        rows = [i for i in range(t) if lens[i] == n]
        groups.append((rows, hist[rows, hist.shape[1] - n :] if n else None))
    return groups


@torch.no_grad()
def run_scaling_law(policy: Any, batch: dict[str, Any], samples: list[int], methods: list[str], k: int,
                    max_prompts: int = 8, seed: int = 0, progress: Any = None,
                    verifier: Any = None) -> ScalingLawResult:  # fmt: skip
    """``policy``: an RL2Policy with rephrases; ``batch``: T preprocessed observations with their ground-truth
    ``action`` chunks (T, chunk, A) and, for ``verifier``, their ``history`` / ``history_len``
    (:func:`split_history`). The oracle picks the candidate closest to the ground truth; ``verifier`` (a
    :class:`~lerobot_rl2.heads.verifiers.Verifier`) ranks the same candidates: the planner draws them again from the
    same seed for each."""
    from lerobot_rl2.heads.verifiers import OracleVerifier

    planner, cfg = policy._planner, policy.config
    own = planner.verifier
    gt = batch["action"].float()
    groups = history_groups(batch)
    rankers = {"oracle": OracleVerifier(), **({"verifier": verifier} if verifier is not None else {})}
    try:
        base = _picks(policy, batch, groups, "vanilla", 1, max_prompts, seed, {"oracle": rankers["oracle"]})
        base = base["oracle"][:, : gt.shape[1]]
        scale = base.amax(0) - gt.amin(0)
        base_err = nrmse(base, gt, scale).numpy()
        order = np.argsort(base_err)
        success, failure = order[:k].tolist(), order[-k:][::-1].tolist()
        curves = {name: {m: {"failure": [], "success": []} for m in methods} for name in rankers}
        errors = {name: {m: {"failure": [], "success": []} for m in methods} for name in rankers}
        for method in methods:
            for n in samples:
                picks = _picks(policy, batch, groups, METHOD_MODES[method], n, max_prompts,
                               seed + CURVE_SEED_OFFSET, rankers)  # fmt: skip
                for name, chosen in picks.items():
                    err = nrmse(chosen[:, : gt.shape[1]], gt, scale).numpy()
                    for which, rows in (("failure", failure), ("success", success)):
                        curves[name][method][which].append(float(err[rows].mean()))
                        errors[name][method][which].append([round(float(e), 6) for e in err[rows]])
                if progress is not None:
                    progress.update(1)
    finally:
        planner.verifier, cfg.mode = own, "vanilla"
    oracle = curves["oracle"]
    fits = {m: {s: fit_exp_power_law(np.array(samples), np.array(c[s])) for s in c} for m, c in oracle.items()}
    name = None if verifier is None else verifier.name
    return ScalingLawResult(base_err, failure, success, oracle, fits, list(samples), name, curves.get("verifier"),
                            errors)  # fmt: skip


def paired_picks(res: ScalingLawResult, n: int, reference: str = "rephrase") -> list[dict[str, Any]]:
    """At N = ``n``, per tuple set, paired by tuple: each method's pick against ``reference``'s (the oracle's picks,
    then the verifier's), and the verifier's pick against a single candidate (N = 1, a pick at random): the mean NRMSE
    of each side, on how many tuples each is the closer, and the exact sign test of those two counts."""
    from lerobot_rl2.evidence.stats import exact_mcnemar

    if n not in res.samples:
        raise ValueError(f"N = {n} is not among the study's sample counts {res.samples}")
    i, rows = res.samples.index(n), []

    def pair(which: str, a_name: str, b_name: str, a: list[float], b: list[float]) -> None:
        x, y = np.asarray(a), np.asarray(b)
        closer_a, closer_b = int((x < y).sum()), int((y < x).sum())
        rows.append({"set": which, "a": a_name, "b": b_name, "mean_a": float(x.mean()), "mean_b": float(y.mean()),
                     "a_closer": closer_a, "b_closer": closer_b, "p": exact_mcnemar(closer_a, closer_b)})  # fmt: skip

    for which in ("failure", "success"):
        for ranker, errs in res.tuple_errors.items():
            others = [m for m in errs if m != reference] if reference in errs else []
            for m in others:
                pair(which, f"{m}, {ranker}", f"{reference}, {ranker}", errs[m][which][i], errs[reference][which][i])
        if "verifier" in res.tuple_errors and 1 in res.samples:
            j = res.samples.index(1)
            for m, e in res.tuple_errors["verifier"].items():
                pair(which, f"{m}, verifier at N = {n}", f"{m}, N = 1", e[which][i], e[which][j])
    return rows


def paired_markdown(rows: list[dict[str, Any]], n: int) -> str:
    """:func:`paired_picks` as a table."""
    lines = [f"### Paired by tuple at N = {n}", "", "| tuples | a | b | mean NRMSE a | mean NRMSE b | a closer | "
             "b closer | exact sign test p |", "|---|---|---|---:|---:|---:|---:|---:|"]  # fmt: skip
    lines += [f"| {r['set']} | {r['a']} | {r['b']} | {r['mean_a']:.4f} | {r['mean_b']:.4f} | {r['a_closer']} | "
              f"{r['b_closer']} | {r['p']:.3g} |" for r in rows]  # fmt: skip
    return "\n".join([*lines, ""])


def _picks(policy: Any, batch: dict[str, Any], groups: list, mode: str, n: int, max_prompts: int, seed: int,
           rankers: dict[str, Any]) -> dict[str, Tensor]:  # fmt: skip
    """Per ranker, the chunk it picks (T, chunk, A) among N candidates of ``mode``. Each history group's candidates
    are drawn from ``seed`` + its index, again for every ranker, so that all rankers choose among the same ones."""
    from lerobot_rl2.data.rephrases import prompts_for
    from lerobot_rl2.inference.planner import rows_of

    planner, cfg, tasks = policy._planner, policy.config, list(batch["task"])
    cfg.mode = mode
    p, s = split_for(n, max_prompts) if mode in ("rephrase", "rbf", "compose_always") else (1, n)
    cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = p, s
    out: dict[str, Tensor] = {}
    for g, (rows, history) in enumerate(groups):
        sub = rows_of(batch, rows, len(tasks))
        prompts = [prompts_for(policy._rephrases, tasks[i], tasks[i], p) for i in rows]
        for name, ranker in rankers.items():
            planner.verifier = ranker
            torch.manual_seed(seed + g)
            chosen = planner.plan(sub, prompts, step=0, history=history)[0].float().cpu()
            if name not in out:
                out[name] = torch.zeros(len(tasks), *chosen.shape[1:])
            out[name][rows] = chosen
    return out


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
            if res.verifier_curves is not None:
                ax.plot(n, res.verifier_curves[method][which], "x--", color=color, alpha=0.8,
                        label=f"{method}, {res.verifier} verifier's pick")  # fmt: skip
        ax.set_xscale("log", base=2)
        ax.set_xlabel("samples N (o: the oracle's pick, x: the verifier's)" if res.verifier else "samples N (oracle)")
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
        if res.verifier_curves is not None:
            lines += [f"Picked by the `{res.verifier}` verifier among the same candidates:", "",
                      "| method | " + " | ".join(f"N={n}" for n in res.samples) + " |",
                      "|---|" + "---:|" * len(res.samples)]  # fmt: skip
            lines += [f"| {m} | " + " | ".join(f"{v:.4f}" for v in c[which]) + " |"
                      for m, c in res.verifier_curves.items()]  # fmt: skip
            lines.append("")
    return "\n".join(lines)

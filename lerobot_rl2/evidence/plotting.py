"""Figures people would rather look at than JSON: detector score curves with their conformal band, balanced
accuracy vs α, ROC; per-episode steering telemetry (detector score vs band, which branch ran)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from lerobot_rl2.heads.conformal import COMBINED_BAND


def _save(fig: Any, path: Path) -> Path:
    """Write ``fig`` to ``path`` (tight layout, 110 dpi) and close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_scores_and_bands(result: Any, path: Path, unit: int, xlabel: str) -> Path:
    """Validation score curves (green: success, red: failure) under the chosen band, one panel per task + combined."""
    tasks = [t for t in result.bands if t != COMBINED_BAND] + [COMBINED_BAND]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for r, c in zip(result.val, result.val_scores, strict=True):
            if task != COMBINED_BAND and r.task != task:
                continue
            ax.plot(np.arange(len(c)) * unit, c, color="tab:green" if r.success else "tab:red", alpha=0.35, lw=1)
        band = result.bands[task][result.alpha]
        ax.plot(np.arange(len(band.upper)) * unit, band.upper, color="black", lw=2, label=f"band α={result.alpha}")
        ax.set_title("combined (unseen tasks)" if task == COMBINED_BAND else task[:40], fontsize=9)
        ax.set_xlabel(xlabel)
    axes[0][0].set_ylabel("failure score")
    axes[0][0].plot([], [], color="tab:green", label="success")
    axes[0][0].plot([], [], color="tab:red", label="failure")
    axes[0][0].legend(fontsize=8)
    return _save(fig, path)


def _plot_alpha_selection(result: Any, path: Path) -> Path:
    """Balanced accuracy (per task and combined), TPR, TNR and detection time vs α; the top and chosen α marked."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for mode, style in (("per_task", "-"), ("combined", "--")):
        ms = result.metrics[mode]
        a = [m.alpha for m in ms]
        ax.plot(a, [m.balanced_accuracy for m in ms], style, color="black", label=f"balanced acc ({mode})")
        if mode == "per_task":
            ax.plot(a, [m.tpr for m in ms], style, color="tab:red", alpha=0.7, label="TPR")
            ax.plot(a, [m.tnr for m in ms], style, color="tab:green", alpha=0.7, label="TNR")
            ax.plot(a, [m.mean_detection_time for m in ms], ":", color="tab:blue", label="detection time / length")
    for a in result.top_alphas:
        ax.axvline(a, color="gray", lw=0.8)
    ax.axvline(result.alpha, color="tab:orange", lw=2, label=f"chosen α={result.alpha}")
    ax.set_xlabel("α")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    return _save(fig, path)


def _plot_roc(result: Any, path: Path) -> Path:
    """ROC of the validation rollouts' max score as a failure predictor."""
    from sklearn.metrics import roc_curve

    fig, ax = plt.subplots(figsize=(4, 4))
    failed = [int(not r.success) for r in result.val]
    fpr, tpr, _ = roc_curve(failed, [float(np.max(c)) for c in result.val_scores])
    ax.plot(fpr, tpr, color="black", label=f"AUC {result.val_auc:.3f}")
    ax.plot([0, 1], [0, 1], ":", color="gray")
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.set_title("validation rollouts (max score)", fontsize=9)
    ax.legend()
    return _save(fig, path)


def plot_detector(result: Any, out_dir: str | Path, replan_steps: int | None = None) -> list[Path]:
    """``scores_and_bands.png``, ``alpha_selection.png``, ``roc.png`` for a
    :class:`~lerobot_rl2.heads.detector_training.DetectorTrainingResult`. Returns the written paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unit = replan_steps or 1
    xlabel = "env step" if replan_steps else "inference step"
    return [
        _plot_scores_and_bands(result, out / "scores_and_bands.png", unit, xlabel),
        _plot_alpha_selection(result, out / "alpha_selection.png"),
        _plot_roc(result, out / "roc.png"),
    ]


def plot_telemetry(steps: list[Any], path: str | Path, n_action_steps: int = 1, env: int = 0) -> Path:
    """One episode (env ``env`` of a batch): detector score vs band with the branch per replanning step, and the
    candidate chunks (first action dim) at each step, base candidates (w = 1) grey, steered ones coloured by w."""
    path = Path(path)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    t = np.array([s.step for s in steps]) * n_action_steps
    score = [s.detector_score[env] for s in steps]
    band = [s.band[env] for s in steps]
    if any(v is not None for v in score):
        ax0.plot(t, [np.nan if v is None else v for v in score], "o-", color="black", label="detector score")
        ax0.plot(t, [np.nan if v is None else v for v in band], "--", color="tab:orange", label="band")
    fired = [s.branch[env] == "compose" or s.branch[env] in ("compose_always", "rl", "concat") for s in steps]
    for x, f in zip(t, fired, strict=True):
        ax0.axvspan(x, x + n_action_steps, color="tab:red" if f else "tab:green", alpha=0.12, lw=0)
    ax0.set_ylabel("failure score")
    ax0.set_title("shaded red: steering ran at that replanning step, green: base sampling", fontsize=9)
    if ax0.lines:
        ax0.legend(fontsize=8)
    cmap = plt.get_cmap("coolwarm_r")
    for x, s in zip(t, steps, strict=True):
        cands = s.extra.get("candidates_obs0")
        if env != 0 or cands is None or len(cands) == 0:
            continue
        cands = cands.float().cpu().numpy()
        w = s.extra["weights"][0].float().cpu().numpy() if "weights" in s.extra else np.ones(len(cands))
        for c, wi in zip(cands, w, strict=True):
            xs = x + np.arange(len(c)) * (n_action_steps / max(len(c), 1))
            ax1.plot(xs, c[:, 0], color="lightgray" if wi >= 1.0 else cmap(wi), lw=0.8, alpha=0.8)
    ax1.set_xlabel("env step")
    ax1.set_ylabel("candidate chunks, dim 0")
    ax1.set_title("grey: base candidates (w = 1); coloured by w, red = more steering (w -> 0)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


REPORT_COLUMNS = 6  # panels per row of rl2-report's figure


def plot_report(rep: dict[str, Any], path: str | Path) -> Path:
    """``rl2-report``'s figure: success rate per mode with its 95 % Wilson interval, one panel per task plus the
    in-domain and OOD averages (:func:`lerobot_rl2.evidence.report.build_report`), at most
    :data:`REPORT_COLUMNS` panels per row."""
    modes = rep["modes"]
    panels = [(t, rep["cells"][t]) for ts in rep["tasks"].values() for t in ts]
    panels += [(f"average ({split})", avg) for split, avg in rep["averages"].items()]
    cols = min(len(panels), REPORT_COLUMNS)
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.4 * rows), sharey=True, squeeze=False)
    colors = plt.cm.tab10(np.arange(len(modes)))
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    for ax, (title, cells) in zip(axes.flat, panels):
        rate = np.array([cells[m]["rate"] if m in cells else np.nan for m in modes], dtype=float)
        lo = np.array([cells[m]["ci"][0] if m in cells else np.nan for m in modes], dtype=float)
        hi = np.array([cells[m]["ci"][1] if m in cells else np.nan for m in modes], dtype=float)
        err = np.nan_to_num(np.stack([rate - lo, hi - rate]))
        ax.bar(np.arange(len(modes)), np.nan_to_num(rate), yerr=err, color=colors, capsize=3)
        ax.set_xticks(np.arange(len(modes)), modes, rotation=60, ha="right", fontsize=7)
        ax.set_title(title, fontsize=8)
        ax.set_ylim(0, 100)
    for row in axes:
        row[0].set_ylabel("success rate (%), 95 % Wilson interval")
    fig.suptitle(f"RL² on {rep['run'].get('suite_title', rep['suite'])}, --scale={rep['scale']}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110, metadata={"Software": None})  # no version stamp: the same records, the same bytes
    plt.close(fig)
    return path

"""Training, calibration and α selection of the failure detector (what ``rl2-train-detector`` runs).

1. rollouts (``rl2-collect-rollouts``) are split 60/40 into train / validation, stratified by task and outcome;
2. a grid over learning rate, λ_reg and the latent's denoising-step aggregation is trained with SAFE's loss
   (:func:`lerobot_rl2.heads.detector.detector_loss`, full-batch Adam) for each seed; the configuration with the best
   validation ROC-AUC (rollout level, max score over the episode) averaged over seeds wins;
3. bands (:func:`lerobot_rl2.heads.conformal.calibrate_band`) are calibrated on the *successful* validation
   rollouts, per task and combined, for every α; balanced accuracy, TPR / TNR and the mean detection time are
   measured on all validation rollouts; :func:`lerobot_rl2.heads.conformal.select_alphas` keeps the top-k α. With
   ``detect_by`` < 1 a failure counts as detected only when flagged early enough for steering to act;
4. optionally, the first-step novelty test is fitted on in-domain rollouts (:func:`fit_novelty_test`).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from lerobot_rl2.bases.latents import step_aggregate
from lerobot_rl2.configuration_rl2 import DetectorConfig
from lerobot_rl2.data.rollouts import Rollout, RolloutError
from lerobot_rl2.heads.conformal import (
    COMBINED_BAND,
    DEFAULT_ALPHAS,
    MIN_CALIBRATION_SUCCESSES,
    ConformalBand,
    DetectionMetrics,
    calibrate_band,
    evaluate_band,
    metrics_from_flags,
    select_alphas,
)
from lerobot_rl2.heads.detector import FailureDetector, detector_loss, make_detector
from lerobot_rl2.heads.novelty import NoveltyTest, fit_novelty

log = logging.getLogger(__name__)


@dataclass
class DetectorGrid:
    """Hyperparameters swept by ``rl2-train-detector`` (SAFE's sweep, trimmed for a CPU)."""

    lrs: list[float] = field(default_factory=lambda: [3e-4, 1e-3])
    lambda_regs: list[float] = field(default_factory=lambda: [1e-3, 1e-2, 1e-1, 1.0])
    step_aggs: list[str] = field(default_factory=lambda: ["first", "mean", "last"])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])


@dataclass
class DetectorTrainingResult:
    model: FailureDetector
    lr: float
    lambda_reg: float
    step_agg: str
    grid: list[dict]  # one row per configuration: hyperparameters, val AUC per seed and mean
    bands: dict[str, dict[float, ConformalBand]]  # task instruction (or "*") -> alpha -> band
    metrics: dict[str, list[DetectionMetrics]]  # "per_task" / "combined" -> one entry per alpha
    top_alphas: list[float]
    top_alphas_unseen: list[float]  # the same ranking with the combined band (the one unseen instructions run)
    # the ranking per task with a band of its own, on that task's validation rollouts alone (the paper's per-task
    # α); a task whose validation rollouts lack either outcome has no entry and runs top_alphas
    top_alphas_per_task: dict[str, list[float]]
    val: list[Rollout]
    val_scores: list[np.ndarray]
    val_auc: float

    @property
    def alpha(self) -> float:
        return self.top_alphas[0]

    @property
    def unseen_alpha(self) -> float:
        return self.top_alphas_unseen[0]

    def report(self) -> dict:
        return {
            "lr": self.lr, "lambda_reg": self.lambda_reg, "step_agg": self.step_agg, "val_roc_auc": self.val_auc,
            "chosen_alpha": self.alpha, "top_alphas": self.top_alphas, "chosen_unseen_alpha": self.unseen_alpha,
            "top_alphas_unseen": self.top_alphas_unseen, "top_alphas_per_task": self.top_alphas_per_task,
            "grid": self.grid,
            "metrics": {k: [asdict(m) for m in v] for k, v in self.metrics.items()},
            "bands": {t: {str(a): b.upper.tolist() for a, b in per.items()} for t, per in self.bands.items()},
            "n_val": len(self.val), "n_val_failed": sum(not r.success for r in self.val),
        }  # fmt: skip


def check_labels(rollouts: list[Rollout], where: str = "the rollouts") -> None:
    """A detector needs both outcomes: say so instead of training on one class or calibrating nothing."""
    n_fail = sum(not r.success for r in rollouts)
    n_succ = len(rollouts) - n_fail
    if n_fail == 0 or n_succ == 0:
        missing = "failed" if n_fail == 0 else "successful"
        raise RolloutError(
            f"{where}: {n_succ} successful and {n_fail} failed episodes. A failure detector needs both, and the "
            f"conformal band needs successful ones. Collect rollouts that include {missing} episodes (more episodes, "
            "harder / easier tasks, or another policy mode) with rl2-collect-rollouts."
        )


def check_trainable(
    rollouts: list[Rollout], train_fraction: float = 0.6, split_seed: int = 0
) -> tuple[list[Rollout], list[Rollout]]:
    """The train / validation split, after checking a detector can be trained on it and a band calibrated (both
    outcomes in each split, >= ``MIN_CALIBRATION_SUCCESSES`` successful validation rollouts); a RolloutError says
    what is missing."""
    check_labels(rollouts)
    train, val = split_rollouts(rollouts, train_fraction, split_seed)
    check_labels(train, "the training split")
    check_labels(val, "the validation split")
    n_succ = sum(r.success for r in val)
    if n_succ < MIN_CALIBRATION_SUCCESSES:
        raise RolloutError(
            f"the validation split holds {n_succ} successful rollouts of {sum(r.success for r in rollouts)} in all; "
            f"calibrating the conformal band needs >= {MIN_CALIBRATION_SUCCESSES}. Collect more rollouts (or with a "
            "stronger policy) with rl2-collect-rollouts."
        )
    return train, val


def split_rollouts(rollouts: list[Rollout], train_fraction: float = 0.6, seed: int = 0) -> tuple[list, list]:
    """60/40 train / validation over rollouts, stratified by (task, outcome)."""
    rng = np.random.default_rng(seed)
    train, val = [], []
    groups: dict[tuple[str, bool], list[Rollout]] = {}
    for r in rollouts:
        groups.setdefault((r.task, r.success), []).append(r)
    for key in sorted(groups):
        g = [groups[key][i] for i in rng.permutation(len(groups[key]))]
        n_train = round(train_fraction * len(g))
        if len(g) > 1:
            n_train = min(max(n_train, 1), len(g) - 1)
        train += g[:n_train]
        val += g[n_train:]
    return train, val


def sequences(rollouts: list[Rollout], step_agg: str) -> list[torch.Tensor]:
    """Per rollout, the detector's latent at every inference step (T, D) with the given step aggregation."""
    return [step_aggregate(torch.from_numpy(r.per_step).transpose(0, 1), step_agg) for r in rollouts]


def first_steps(rollouts: list[Rollout], step_agg: str) -> np.ndarray:
    """(N, D): the detector's latent at each rollout's first replanning step."""
    return np.stack([s[0].numpy() for s in sequences(rollouts, step_agg)])


def fit_novelty_test(known: list[Rollout], step_agg: str, train_fraction: float = 0.6, seed: int = 0) -> NoveltyTest:
    """The first-step novelty test (:mod:`lerobot_rl2.heads.novelty`) from in-domain rollouts, split as the
    detector's are (stratified by task and outcome): the train part is the reference, the rest calibrates it."""
    reference, calibration = split_rollouts(known, train_fraction, seed)
    return fit_novelty(first_steps(reference, step_agg), first_steps(calibration, step_agg))


def _pad(seqs: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    t = max(len(s) for s in seqs)
    x = torch.zeros(len(seqs), t, seqs[0].shape[-1])
    mask = torch.zeros(len(seqs), t, dtype=torch.bool)
    for i, s in enumerate(seqs):
        x[i, : len(s)] = s
        mask[i, : len(s)] = True
    return x, mask


def fit_detector(cfg: DetectorConfig, seqs: list[torch.Tensor], failed: list[bool], lr: float, lambda_reg: float,
                 epochs: int, seed: int) -> FailureDetector:  # fmt: skip
    """Full-batch Adam on SAFE's loss."""
    torch.manual_seed(seed)
    model = make_detector(cfg, seqs[0].shape[-1])
    x, mask = _pad(seqs)
    y = torch.tensor(failed, dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    for _ in range(epochs):
        loss, _info = detector_loss(model, x, mask, y, lambda_reg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


@torch.no_grad()
def score_curves(model: FailureDetector, seqs: list[torch.Tensor]) -> list[np.ndarray]:
    """Failure score per inference step of each rollout."""
    x, _mask = _pad(seqs)
    s = model(x).numpy()
    return [s[i, : len(q)] for i, q in enumerate(seqs)]


def rollout_auc(curves: list[np.ndarray], failed: list[bool]) -> float:
    """ROC-AUC of the episode's max failure score (failure = positive)."""
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(np.asarray(failed, int), [float(np.max(c)) for c in curves]))


def calibrate_all(val: list[Rollout], curves: list[np.ndarray], alphas: list[float]) -> dict:
    """Bands per task instruction (≥ MIN_CALIBRATION_SUCCESSES successful validation rollouts each) and combined,
    for every α."""
    by_task: dict[str, list[np.ndarray]] = {}
    for r, c in zip(val, curves, strict=True):
        if r.success:
            by_task.setdefault(r.task, []).append(c)
    all_succ = [c for cs in by_task.values() for c in cs]
    bands = {COMBINED_BAND: {a: calibrate_band(all_succ, a) for a in alphas}}
    for task, cs in sorted(by_task.items()):
        if len(cs) < MIN_CALIBRATION_SUCCESSES:
            log.warning("task %r has %d successful validation rollouts (< %d): it uses the combined band", task,
                        len(cs), MIN_CALIBRATION_SUCCESSES)  # fmt: skip
            continue
        bands[task] = {a: calibrate_band(cs, a) for a in alphas}
    return bands


def evaluate_alphas(bands: dict, val: list[Rollout], curves: list[np.ndarray], alphas: list[float],
                    detect_by: float = 1.0) -> dict:  # fmt: skip
    """Detection metrics per α with per-task bands (combined where a task has none) and with the combined band
    (``detect_by``: see :func:`~lerobot_rl2.heads.conformal.metrics_from_flags`)."""
    failed = [not r.success for r in val]
    out: dict[str, list[DetectionMetrics]] = {"per_task": [], "combined": []}
    for a in alphas:
        out["combined"].append(evaluate_band(bands[COMBINED_BAND][a], curves, failed, detect_by))
        upper = [bands.get(r.task, bands[COMBINED_BAND])[a] for r in val]
        flags = [u.first_flag(c) for u, c in zip(upper, curves, strict=True)]
        out["per_task"].append(metrics_from_flags(a, flags, [len(c) for c in curves], failed, detect_by))
    return out


def rank_alphas_per_task(bands: dict, val: list[Rollout], curves: list[np.ndarray], alphas: list[float],
                         detect_by: float, k: int, steering_beats_base: bool) -> dict[str, list[float]]:  # fmt: skip
    """The top-``k`` α of each task with a band of its own, by balanced accuracy of that band on the task's own
    validation rollouts; tasks whose rollouts lack a failure or a success are left out."""
    ranked = {}
    for task in sorted(t for t in bands if t != COMBINED_BAND):
        own = [(r, c) for r, c in zip(val, curves, strict=True) if r.task == task]
        failed = [not r.success for r, _ in own]
        if all(failed) or not any(failed):
            continue
        metrics = [evaluate_band(bands[task][a], [c for _, c in own], failed, detect_by) for a in alphas]
        ranked[task] = select_alphas(metrics, k=k, steering_beats_base=steering_beats_base)
    return ranked


def train_and_calibrate(
    rollouts: list[Rollout], cfg: DetectorConfig, grid: DetectorGrid | None = None, epochs: int = 300,
    alphas: list[float] | tuple[float, ...] = DEFAULT_ALPHAS, top_k: int = 3, steering_beats_base: bool = True,
    train_fraction: float = 0.6, band_mode: str = "per_task", split_seed: int = 0, detect_by: float = 1.0,
) -> DetectorTrainingResult:  # fmt: skip
    """Grid search by validation ROC-AUC, then bands and α selection (see the module docstring); ``detect_by``:
    the fraction of an episode within which a failure must be flagged to count as detected."""
    grid = grid or DetectorGrid()
    train, val = check_trainable(rollouts, train_fraction, split_seed)
    alphas = [float(a) for a in alphas]
    rows, best = [], None
    combos = list(itertools.product(grid.step_aggs, grid.lrs, grid.lambda_regs))
    for step_agg, lr, lam in tqdm(combos, desc="detector grid", unit="cfg"):
        tr, va = sequences(train, step_agg), sequences(val, step_agg)
        aucs, models = [], []
        for seed in grid.seeds:
            model = fit_detector(cfg, tr, [not r.success for r in train], lr, lam, epochs, seed)
            aucs.append(rollout_auc(score_curves(model, va), [not r.success for r in val]))
            models.append(model)
        row = {"step_agg": step_agg, "lr": lr, "lambda_reg": lam, "val_auc": aucs, "mean_val_auc": float(np.mean(aucs))}
        rows.append(row)
        if best is None or row["mean_val_auc"] > best[0]["mean_val_auc"]:
            best = (row, models[int(np.argmax(aucs))], va, max(aucs))
    row, model, va, auc = best
    curves = score_curves(model, va)
    bands = calibrate_all(val, curves, alphas)
    metrics = evaluate_alphas(bands, val, curves, alphas, detect_by)
    top = select_alphas(metrics[band_mode], k=top_k, steering_beats_base=steering_beats_base)
    top_unseen = select_alphas(metrics["combined"], k=top_k, steering_beats_base=steering_beats_base)
    per_task = rank_alphas_per_task(bands, val, curves, alphas, detect_by, top_k, steering_beats_base)
    return DetectorTrainingResult(
        model=model, lr=row["lr"], lambda_reg=row["lambda_reg"], step_agg=row["step_agg"], grid=rows, bands=bands,
        metrics=metrics, top_alphas=top, top_alphas_unseen=top_unseen, top_alphas_per_task=per_task, val=val,
        val_scores=curves, val_auc=auc,
    )  # fmt: skip

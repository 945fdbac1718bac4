"""``rl2-train-detector``: train the SAFE failure detector on collected rollouts, calibrate its conformal bands
per task and combined for every α, pick α (the paper's heuristic), and write an rl2 checkpoint holding it all.

    rl2-train-detector --rollouts='[data/rl2_rollouts]' --policy.path=<rl2 checkpoint or base VLA> \\
        --output_dir=outputs/rl2_detector [--detector.type=lstm] [--steering_beats_base=true]

Writes ``<output_dir>/pretrained_model`` (the rl2 checkpoint: steering head as given, detector weights, bands,
chosen α; evaluate it with ``lerobot-eval --policy.path=... --policy.mode=compose_adaptive``), ``plots/``
(score curves with bands, balanced accuracy vs α, ROC) and ``detector_report.json`` (grid, metrics, bands).
Without ``--policy.path`` the rollouts' base VLA is wrapped (a fresh, untrained steering head).
"""

import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig

from lerobot_rl2.configuration_rl2 import DetectorConfig
from lerobot_rl2.heads.conformal import DEFAULT_ALPHAS
from lerobot_rl2.heads.detector_training import DetectorGrid


@dataclass
class TrainDetectorConfig:
    rollouts: list[str] = field(default_factory=list)  # rl2-collect-rollouts roots (same policy and tasks family)
    policy: PreTrainedConfig | None = None  # --policy.path=<rl2 checkpoint or base>; default: the rollouts' base
    output_dir: str = "outputs/rl2_detector"
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    grid: DetectorGrid = field(default_factory=DetectorGrid)
    epochs: int = 300
    alphas: list[float] = field(default_factory=lambda: list(DEFAULT_ALPHAS))
    top_k: int = 3
    # The paper's tie rule: prefer larger α (steer more) if the steering head alone beats the base, else smaller.
    steering_beats_base: bool = True
    train_fraction: float = 0.6
    band: str = "per_task"  # which bands α is selected on: per_task | combined
    # a failed validation rollout counts as detected when flagged within this fraction of its steps (1.0: anywhere,
    # the paper's rule, which favours late, sure detections; steering needs to start early enough to act)
    detect_by: float = 1.0
    # in-domain rollouts (rl2-collect-rollouts roots) that fit the first-step novelty test (lerobot_rl2.heads.novelty);
    # empty: no test (--policy.detector.novelty_alpha then has nothing to run)
    novelty_rollouts: list[str] = field(default_factory=list)
    device: str = "cpu"

    def __post_init__(self) -> None:
        from lerobot_rl2.scripts.common import policy_path_from_cli

        if not 0.0 < self.detect_by <= 1.0:
            raise ValueError(f"--detect_by={self.detect_by}: give a fraction of the episode in (0, 1]")
        if not self.rollouts:
            raise ValueError("give the rollouts to train on: --rollouts='[data/rl2_rollouts]' (rl2-collect-rollouts)")
        self._policy_path, self._policy_overrides = policy_path_from_cli()

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def _same_base(a: str, b: str) -> bool:
    pa, pb = Path(a), Path(b)
    return pa.resolve() == pb.resolve() if pa.exists() and pb.exists() else a == b


def _check_rollouts_base(pcfg, meta: dict) -> None:
    """The rollouts' base (its path and weights fingerprint, recorded by rl2-collect-rollouts) must be the policy's:
    a fine-tune at the same path has other latents."""
    from lerobot_rl2.bases.loading import BaseCheckpointError, resolve_base_dir, weights_fingerprint
    from lerobot_rl2.data.rollouts import RolloutError

    if not _same_base(str(pcfg.base_policy_path), meta["base_policy_path"]):
        raise RolloutError(
            f"the rollouts hold latents of the base {meta['base_policy_path']!r}, the policy wraps "
            f"{pcfg.base_policy_path!r}: a detector only reads the latents of the base it was trained on."
        )
    made = meta.get("base_weights")
    try:
        here = weights_fingerprint(resolve_base_dir(pcfg.base_policy_path, pcfg.base_policy_revision))
    except BaseCheckpointError:  # weights in another format: nothing to compare
        return
    if made is not None and made != here:
        raise RolloutError(
            f"the rollouts were collected with a base whose weights fingerprint is {made}, and "
            f"{pcfg.base_policy_path} now has {here}: a detector reads the latents of the base that made its "
            "rollouts. Collect them again with this base (rl2-collect-rollouts --root=<a new root>)."
        )


def run(cfg: TrainDetectorConfig) -> dict:
    from lerobot_rl2 import make_rl2_pre_post_processors
    from lerobot_rl2.data.inputs import check_writable

    check_writable(cfg.output_dir, "--output_dir")
    from lerobot_rl2.data.inputs import dataset_fingerprint
    from lerobot_rl2.data.rollouts import RolloutError
    from lerobot_rl2.evidence.plotting import plot_detector
    from lerobot_rl2.heads.detector_training import fit_novelty_test, train_and_calibrate
    from lerobot_rl2.scripts.common import load_rl2_policy, rl2_config_from_path

    rollouts, meta = _load_all(cfg.rollouts)
    known = _load_all(cfg.novelty_rollouts, meta)[0] if cfg.novelty_rollouts else None
    path = cfg._policy_path or meta["base_policy_path"]
    pcfg = rl2_config_from_path(path, [*cfg._policy_overrides, f"--device={cfg.device}"])
    _check_rollouts_base(pcfg, meta)
    lat = pcfg.latent
    if (lat.token_agg, lat.drop_state_token) != (meta["latent"]["token_agg"], meta["latent"]["drop_state_token"]):
        raise RolloutError(
            f"the rollouts' latents were reduced over tokens with {meta['latent']}, the policy uses "
            f"{{'token_agg': {lat.token_agg!r}, 'drop_state_token': {lat.drop_state_token}}}; re-collect the rollouts "
            "with this policy, or set --policy.latent.* to match."
        )
    for name in ("type", "hidden_dim", "num_layers"):
        setattr(pcfg.detector, name, getattr(cfg.detector, name))
    result = train_and_calibrate(
        rollouts, cfg.detector, cfg.grid, epochs=cfg.epochs, alphas=cfg.alphas, top_k=cfg.top_k,
        steering_beats_base=cfg.steering_beats_base, train_fraction=cfg.train_fraction, band_mode=cfg.band,
        detect_by=cfg.detect_by,
    )  # fmt: skip
    policy = load_rl2_policy(pcfg)
    pcfg.detector.lr, pcfg.detector.lambda_reg, pcfg.detector.band = result.lr, result.lambda_reg, cfg.band
    policy.set_detector(result.model, step_agg=result.step_agg)
    novelty = None if known is None else fit_novelty_test(known, result.step_agg, cfg.train_fraction)
    policy.set_detector_bands({t: {a: b.upper for a, b in per.items()} for t, per in result.bands.items()},
                              alpha=result.alpha, replan_steps=meta["n_action_steps"],
                              unseen_alpha=result.unseen_alpha if cfg.band == "per_task" else None,
                              novelty=novelty)  # fmt: skip
    out = Path(cfg.output_dir)
    ckpt = out / "pretrained_model"
    policy.rl2_state.provenance["detector_rollouts"] = [dataset_fingerprint(Path(r)) for r in cfg.rollouts]
    policy.save_pretrained(ckpt)
    for proc in make_rl2_pre_post_processors(policy.config):
        proc.save_pretrained(ckpt)
    report = result.report() | {"checkpoint": str(ckpt), "rollouts": cfg.rollouts, "n_rollouts": len(rollouts),
                                "detect_by": cfg.detect_by}  # fmt: skip
    if novelty is not None:
        report["novelty"] = {"rollouts": cfg.novelty_rollouts, "n_reference": len(novelty.reference),
                             "n_calibration": len(novelty.calibration), "k": novelty.k}  # fmt: skip
    report["plots"] = [str(p) for p in plot_detector(result, out / "plots", meta["n_action_steps"])]
    (out / "detector_report.json").write_text(json.dumps(report, indent=2))
    _print_summary(result, ckpt)
    return report


def _load_all(roots: list[str], like: dict | None = None) -> tuple[list, dict]:
    """The rollouts of every root, and the first one's metadata (``like``'s, when given): all must come from one base
    (path and weights), latent and replanning rate."""
    from lerobot_rl2.data.rollouts import RolloutError, load_rollouts

    rollouts, metas = [], []
    for root in roots:
        r, m = load_rollouts(root)
        rollouts += r
        metas.append(m)
    meta = like or metas[0]
    keys = ("base_policy_path", "base_weights", "latent", "n_action_steps")
    for root, m in zip(roots, metas, strict=True):
        differ = [k for k in keys if m.get(k) != meta.get(k)]
        if differ:
            first = roots[0] if like is None else "--rollouts"
            raise RolloutError(f"{root} was collected with another {', '.join(differ)} than {first}: give rollouts "
                               "of one policy")  # fmt: skip
    return rollouts, meta


def _print_summary(result, ckpt: Path) -> None:
    print(f"detector: step_agg={result.step_agg} lr={result.lr} lambda_reg={result.lambda_reg} "
          f"val ROC-AUC={result.val_auc:.3f}")  # fmt: skip
    print(f"{'alpha':>6} {'bal.acc':>8} {'TPR':>6} {'TNR':>6} {'det.time':>9}")
    for m in result.metrics["per_task"]:
        mark = " <- chosen" if m.alpha == result.alpha else (" (top-k)" if m.alpha in result.top_alphas else "")
        m_time = m.mean_detection_time
        print(f"{m.alpha:>6.2f} {m.balanced_accuracy:>8.3f} {m.tpr:>6.2f} {m.tnr:>6.2f} {m_time:>9.2f}{mark}")
    print(f"unseen instructions (combined band): alpha {result.unseen_alpha} (top-k {result.top_alphas_unseen})")
    print(f"checkpoint: {ckpt}")


def main() -> None:
    from lerobot_rl2.scripts.common import run_cli

    run_cli(TrainDetectorConfig, run)


if __name__ == "__main__":
    main()

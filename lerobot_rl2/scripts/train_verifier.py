"""``rl2-train-verifier``: train the CoVer-style contrastive verifier on demonstrations (a LeRobotDataset, e.g.
``rl2-make-demos``), report its held-out top-1 accuracy, and install it in an rl2 checkpoint.

    rl2-train-verifier --dataset_root=data/piperx_demos --policy.path=<rl2 checkpoint or base VLA> \\
        --rephrases_path=rl2:rephrases_piperx.yaml --steps=2000 --output_dir=outputs/rl2_verifier \\
        --candidate_frames=4000 --policy.rephrases_path=rl2:rephrases_piperx.yaml \\
        --policy.sampling.num_prompts=4 --policy.sampling.samples_per_prompt=3 --verifier.chunk=10

This is not a ``lerobot-train`` target: the verifier learns from images, instructions and action sequences (the
demos' and, with ``--candidate_frames``, the policy's own samples), never from the base's latents. Writes
``<output_dir>/pretrained_model`` (the rl2 checkpoint with ``--policy.verifier.type=contrastive``; evaluate it with
lerobot-eval), ``verifier_report.json`` (top-1 accuracy on held-out episodes vs chance, per negative kind; with
``--ranking_val_frames``, the ranking of the policy's own candidates on held-out episodes: Spearman, pick / random /
oracle distance to the demo chunk) and ``plots/verifier_loss.png``. With ``--candidate_frames`` the policy (its
``--policy.sampling.*`` P x S, its rephrases and steering head) samples its candidates at that many training frames
and the verifier also learns to rank them by distance to the demo chunk (:mod:`lerobot_rl2.heads.contrastive`).
``--verifier.chunk``: how many actions of each candidate it judges; set it to the policy's executed actions
(``n_action_steps``).
"""

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig

from lerobot_rl2.configuration_rl2 import VerifierConfig


@dataclass
class TrainVerifierConfig:
    dataset_root: str = "data/piperx_demos"
    dataset_repo_id: str = "local/piperx_demos"
    policy: PreTrainedConfig | None = None  # --policy.path=<rl2 checkpoint or base VLA> to install the verifier in
    output_dir: str = "outputs/rl2_verifier"
    verifier: VerifierConfig = field(default_factory=lambda: VerifierConfig(type="contrastive"))
    rephrases_path: str | None = None  # instruction augmentation
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    val_fraction: float = 0.2  # held-out episodes per task
    # the base's own candidates (P x S of one replanning step, plain and composed) at this many training frames,
    # evenly spaced, ranked by distance to the demo chunk: the ranking loss (0: InfoNCE only)
    candidate_frames: int = 0
    rank_weight: float = 1.0
    rank_batch_size: int = 64  # frames per ranking batch, each with its P x S candidates (16 ranked worse)
    ranking_val_frames: int = 256  # held-out frames for the candidate-ranking test (0: skip it)
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        from lerobot_rl2.scripts.common import policy_path_from_cli

        self._policy_path, self._policy_overrides = policy_path_from_cli()
        if not self._policy_path:
            raise ValueError("give the rl2 checkpoint (or base VLA) to install the verifier in: --policy.path=...")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def _split(ex, val_fraction: float):
    """Whole episodes held out: the last ``val_fraction`` of each instruction's episodes."""
    import numpy as np

    val_eps = set()
    instr = np.array(ex.instructions)
    for t in sorted(set(ex.instructions)):
        eps = sorted(set(ex.episode[instr == t].tolist()))
        n_val = max(1, round(val_fraction * len(eps))) if len(eps) > 1 else 0
        val_eps |= set(eps[len(eps) - n_val :])
    is_val = np.array([e in val_eps for e in ex.episode])
    return ex.take(np.flatnonzero(~is_val)), ex.take(np.flatnonzero(is_val))


def _spaced(ex, n: int):
    """``n`` examples evenly spaced over ``ex`` (all of them if it has fewer)."""
    import numpy as np

    return ex.take(np.unique(np.linspace(0, len(ex) - 1, min(n, len(ex))).round().astype(int)))


def _examples(cfg: TrainVerifierConfig):
    """The demo dataset, its verifier examples and their train / held-out split; ValueError for a dataset the
    verifier cannot learn from."""
    from lerobot_rl2.data.inputs import open_dataset
    from lerobot_rl2.heads.contrastive import examples_from_dataset

    vc = cfg.verifier
    ds = open_dataset(cfg.dataset_repo_id, cfg.dataset_root, "--dataset_root")
    if vc.camera not in ds.meta.features:
        cams = [k for k, f in ds.meta.features.items() if f["dtype"] in ("image", "video")]
        raise ValueError(f"the dataset has no {vc.camera!r} (it has {cams}); set --verifier.camera")
    ex = examples_from_dataset(ds, vc.camera, vc.contrastive_history, vc.chunk)
    train, val = _split(ex, cfg.val_fraction)
    if len(val) == 0:
        raise ValueError("no episode can be held out for validation: every instruction of the dataset has one episode; "
                         "record more episodes per instruction")  # fmt: skip
    if len(set(ex.instructions)) < 2:
        raise ValueError("the verifier learns which actions fit which instruction: give demos of at least two tasks")
    return ds, ex, train, val


def _load_policy(cfg: TrainVerifierConfig):
    """The rl2 policy of ``--policy.path`` (eval mode), under a weightless verifier of the ``--verifier.*`` sizes."""
    import torch

    from lerobot_rl2.scripts.common import load_rl2_policy, rl2_config_from_path

    pcfg = rl2_config_from_path(cfg._policy_path, [*cfg._policy_overrides, f"--device={cfg.device}"])
    # the contrastive model is installed once trained (install_contrastive_verifier); until then the candidates are
    # sampled with the --verifier.* sizes under a verifier that needs no weights
    pcfg.verifier = VerifierConfig(**{**asdict(cfg.verifier), "type": "random"})
    torch.manual_seed(cfg.seed)  # heads that a base-only --policy.path leaves untrained start from the same weights
    return load_rl2_policy(pcfg).eval()


def _sample_candidates(cfg: TrainVerifierConfig, policy, ds, train, val) -> tuple:
    """The policy's own ranked candidates at training frames and at held-out frames (None where 0 are asked)."""
    from lerobot_rl2.heads.contrastive import sample_base_candidates

    ranked = val_ranked = None
    if cfg.candidate_frames > 0:
        ranked = sample_base_candidates(policy, ds, _spaced(train, cfg.candidate_frames), seed=cfg.seed)
    if cfg.ranking_val_frames > 0:
        val_ranked = sample_base_candidates(policy, ds, _spaced(val, cfg.ranking_val_frames), seed=cfg.seed + 1)
    return ranked, val_ranked


def _train(cfg: TrainVerifierConfig, ex, train, val, ranked, val_ranked) -> tuple:
    """Train the contrastive verifier; the model, its per-step losses and its held-out metrics."""
    import torch

    from lerobot_rl2.data.rephrases import load_rephrases
    from lerobot_rl2.heads.contrastive import ContrastiveVerifierModel, candidate_ranking, top1_accuracy, train_verifier

    torch.manual_seed(cfg.seed)  # the initialisation too: a re-run trains the same verifier
    model = ContrastiveVerifierModel(cfg.verifier, ex.chunks.shape[-1])
    rephrases = load_rephrases(cfg.rephrases_path) if cfg.rephrases_path else None
    losses = train_verifier(model, train, cfg.steps, cfg.batch_size, cfg.lr, rephrases, cfg.seed, ranked,
                            cfg.rank_weight, cfg.rank_batch_size)  # fmt: skip
    metrics = top1_accuracy(model, val, seed=cfg.seed)
    if val_ranked is not None:
        metrics |= candidate_ranking(model, val_ranked)
    return model, losses, metrics


def _save_checkpoint(policy, ckpt: Path) -> None:
    """Write ``policy`` and its rl2 pre/post-processors to ``ckpt``."""
    from lerobot_rl2 import make_rl2_pre_post_processors

    policy.save_pretrained(ckpt)
    for proc in make_rl2_pre_post_processors(policy.config):
        proc.save_pretrained(ckpt)


def _plot_losses(losses: list, metrics: dict, ranking: bool, ranked_val: bool, path: Path) -> None:
    """The training loss curve, titled with the held-out metrics (``ranking``: the loss includes the ranking term;
    ``ranked_val``: the metrics include the candidate ranking)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(losses, lw=0.8)
    ax.set_xlabel("step")
    ax.set_ylabel("InfoNCE loss" + (" + ranking loss" if ranking else ""))
    title = f"held-out top-1 {metrics['top1_all']:.2f} (chance {metrics['chance_all']:.2f})"
    if ranked_val:
        title += f"; base candidates: Spearman {metrics['rank_spearman']:.2f}, regret {metrics['rank_pick_regret']:.2f}"
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(cfg: TrainVerifierConfig) -> dict:
    import matplotlib

    from lerobot_rl2.data.inputs import check_writable

    check_writable(cfg.output_dir, "--output_dir")

    matplotlib.use("Agg")

    ds, ex, train, val = _examples(cfg)
    policy = _load_policy(cfg)
    ranked, val_ranked = _sample_candidates(cfg, policy, ds, train, val)
    model, losses, metrics = _train(cfg, ex, train, val, ranked, val_ranked)

    policy.install_contrastive_verifier(model, cfg.verifier)
    out = Path(cfg.output_dir)
    ckpt = out / "pretrained_model"
    _save_checkpoint(policy, ckpt)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    _plot_losses(losses, metrics, ranked is not None, val_ranked is not None, out / "plots" / "verifier_loss.png")
    report = {"checkpoint": str(ckpt), "n_train": len(train), "n_val": len(val), "final_loss": losses[-1],
              "n_ranked": 0 if ranked is None else len(ranked), **metrics}  # fmt: skip
    (out / "verifier_report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return report


def main() -> None:
    from lerobot_rl2.scripts.common import run_cli

    run_cli(TrainVerifierConfig, run)


if __name__ == "__main__":
    main()

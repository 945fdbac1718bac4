"""``rl2-scaling-law``: mean NRMSE vs number of samples (oracle verifier) per steering method, on failure and
success tuples of a LeRobot dataset, with exp(a·N^b) fits (the paper's Section IV;
:mod:`lerobot_rl2.evidence.scaling_law`)::

    rl2-scaling-law --policy_path=<rl2 checkpoint> --repo_id=<id> --root=<dataset dir> \\
        --rephrases_path=rl2:rephrases_piperx.yaml --tuples=256 --k=64 --output_dir=outputs/scaling_law

Writes ``scaling_law.md`` (table + fits), ``scaling_law.json`` and ``scaling_law.png`` (one panel per tuple set).
``--verifier_pick=true`` also ranks the same candidates by the checkpoint's own verifier (``--policy.verifier`` of
``--policy_path``, e.g. a ``verifier/pretrained_model`` of ``rl2-pipeline``), each tuple with its executed-action
history read from the dataset, as inference gives it; ``--paired_at=<N>`` adds tuple-by-tuple comparisons of the
picks at that N (exact sign tests). ``--from_json=<dir>/scaling_law.json`` writes a study's tables and plot again
from its JSON alone.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import draccus
import numpy as np
from tqdm import tqdm

from lerobot_rl2.configs import bundled
from lerobot_rl2.evidence.scaling_law import (
    METHOD_MODES,
    ScalingLawResult,
    paired_markdown,
    paired_picks,
    plot_scaling_law,
    table_markdown,
)


@dataclass
class ScalingLawConfig:
    policy_path: str = ""  # an rl2 checkpoint (base + steering head)
    repo_id: str = ""
    root: str | None = None
    rephrases_path: str = str(bundled("rephrases_piperx.yaml"))
    tuples: int = 256  # T dataset frames, evenly spaced
    k: int = 64  # failure / success set size
    samples: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16, 32, 64])
    methods: list[str] = field(default_factory=lambda: list(METHOD_MODES))
    max_prompts: int = 8
    batch_size: int = 64  # tuples per planner call
    output_dir: str = "outputs/rl2_scaling_law"
    seed: int = 0
    device: str = "cpu"
    # also the pick of the checkpoint's own verifier among the same candidates (its curve beside the oracle's)
    verifier_pick: bool = False
    paired_at: int | None = None  # an N of --samples: the picks there compared tuple by tuple (exact sign tests)
    # a scaling_law.json written before: its tables and plot written again from it alone (no model, no dataset)
    from_json: str | None = None


def run(cfg: ScalingLawConfig) -> Path:
    from lerobot_rl2.evidence.scaling_law import result_from_json, run_scaling_law

    for name in () if cfg.from_json else ("policy_path", "repo_id"):
        if not getattr(cfg, name):
            raise SystemExit(f"rl2-scaling-law: --{name} is required")
    bad = [m for m in cfg.methods if m not in METHOD_MODES]
    if bad or 2 * cfg.k > cfg.tuples:
        raise SystemExit(f"rl2-scaling-law: methods must be in {list(METHOD_MODES)} and 2k <= tuples (got {bad})")
    if cfg.paired_at is not None and cfg.paired_at not in cfg.samples:
        raise SystemExit(f"rl2-scaling-law: --paired_at={cfg.paired_at} is not in --samples={cfg.samples}")
    if cfg.from_json:  # the study's own --paired_at, written wherever --output_dir says
        payload = json.loads(Path(cfg.from_json).read_text())
        return write_study(result_from_json(payload), replace(cfg, paired_at=payload["config"].get("paired_at")))
    policy = _load_policy(cfg)
    batch = _tuples(cfg, policy)
    total = len(cfg.methods) * len(cfg.samples)
    verifier = policy._planner.verifier if cfg.verifier_pick else None
    with tqdm(total=total, desc="rl2-scaling-law", unit="curve point") as bar:
        res = run_scaling_law(policy, batch, cfg.samples, cfg.methods, cfg.k, cfg.max_prompts, cfg.seed, bar,
                              verifier=verifier)  # fmt: skip
    return write_study(res, cfg)


def write_study(res: ScalingLawResult, cfg: ScalingLawConfig) -> Path:
    """``scaling_law.json`` (every pick's error: what the tables are computed from), ``scaling_law.md`` and the plot."""
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = {**{k: v for k, v in asdict(res).items() if k != "base_nrmse"},
               "base_nrmse": res.base_nrmse.tolist(), "config": asdict(cfg)}  # fmt: skip
    picked = f"oracle verifier{f' and the {res.verifier} verifier' if res.verifier else ''}"
    text = f"# Test-time scaling law ({len(res.base_nrmse)} tuples, k={len(res.failure)}, {picked})\n\n"
    text += table_markdown(res)
    if cfg.paired_at is not None:
        payload["paired"] = paired_picks(res, cfg.paired_at)
        text += "\n" + paired_markdown(payload["paired"], cfg.paired_at)
    if not cfg.from_json:  # a table written again from its JSON leaves the JSON as it was
        (out / "scaling_law.json").write_text(json.dumps(payload) + "\n")
    (out / "scaling_law.md").write_text(text)
    plot_scaling_law(res, out / "scaling_law.png")
    print(text)
    return out


def _load_policy(cfg: ScalingLawConfig):
    """The checkpoint with the scaling law's rephrases; its own verifier for ``--verifier_pick``, else the oracle."""
    from lerobot_rl2 import RL2Config, RL2Policy

    pcfg = RL2Config.from_pretrained(cfg.policy_path)
    if cfg.verifier_pick and pcfg.verifier.type == "oracle":
        raise SystemExit("rl2-scaling-law: --verifier_pick=true compares a deployable verifier with the oracle, and "
                         f"{cfg.policy_path} has --policy.verifier.type=oracle; give a checkpoint with its own "
                         "verifier (e.g. <run>/verifier/pretrained_model)")  # fmt: skip
    if not cfg.verifier_pick:
        pcfg.verifier.type = "oracle"
    pcfg.rephrases_path, pcfg.device = cfg.rephrases_path, cfg.device
    return RL2Policy.from_pretrained(cfg.policy_path, config=pcfg).eval()


def _tuples(cfg: ScalingLawConfig, policy) -> dict:
    """T evenly spaced dataset frames, preprocessed, with their ground-truth chunks (and, for ``--verifier_pick``,
    the executed actions before each: ``history`` / ``history_len``)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from torch.utils.data import default_collate

    from lerobot_rl2 import make_rl2_pre_post_processors
    from lerobot_rl2.evidence.scaling_law import split_history

    pre, _ = make_rl2_pre_post_processors(policy.config)
    meta = LeRobotDataset(cfg.repo_id, root=cfg.root).meta
    chunk = policy.config.chunk_size
    h = policy.config.verifier.contrastive_history if cfg.verifier_pick else 0
    window = {"action": [i / meta.fps for i in range(-h, chunk)]}
    ds = LeRobotDataset(cfg.repo_id, root=cfg.root, delta_timestamps=window)
    idx = np.linspace(0, len(ds) - 1, cfg.tuples).round().astype(int)
    keys = [*policy.config.input_features, "action", "action_is_pad", "task"]
    frames = [{k: ds[int(i)][k] for k in keys} for i in tqdm(idx, desc="tuples", unit="frame")]
    raw = default_collate(frames)
    history, history_len, raw["action"] = split_history(raw["action"], raw.pop("action_is_pad"), h)
    batch = pre(raw)
    if cfg.verifier_pick:
        batch["history"], batch["history_len"] = history, history_len
    return batch


def main() -> None:
    run(draccus.parse(ScalingLawConfig))


if __name__ == "__main__":
    main()

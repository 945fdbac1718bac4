"""``rl2-extract-latents``: add the frozen base's latents (and offline-RL targets) to a LeRobotDataset.

Reads any LeRobotDataset v3 (``--repo_id`` with optional ``--root``) and writes a *derived* dataset to
``--output_dir`` holding every original column plus the ``rl2.*`` columns described in
:mod:`lerobot_rl2.data.extraction`; statistics are recomputed for the new columns.

An ``rl2-collect-rollouts --keep_images=true`` dataset is read as the demos are: its own latents, reward and labels
are left out, and its rewards follow the convention with its success labels (a failed episode is never terminal), so
that ``rl2-merge-latents`` can put the two derived datasets together.

- **Resumable**: each batch of frames is written atomically to ``<work_dir>/batch-XXXXXX.safetensors``
  before the next starts; a re-run skips finished batches (same batch boundaries, same per-frame noise:
  identical values), so a kill loses at most the batch in flight and never duplicates a frame.
- **Shardable**: under ``accelerate launch --num_processes=K rl2-extract-latents ...`` process p takes
  batches p, p+K, …; the main process assembles the dataset once all batches exist.

Example::

    rl2-extract-latents --repo_id=local/piperx_demos --root=data/demos \\
        --base_policy_path=outputs/base/checkpoints/last/pretrained_model \\
        --output_dir=data/demos_latents --horizon=4
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from lerobot_rl2.configuration_rl2 import LatentConfig
from lerobot_rl2.data.extraction import (
    BASE_ACTION,
    CHUNK_REWARD,
    LATENT,
    META_FILE,
    NEXT_LATENT,
    NEXT_MASK,
    RL2_PREFIX,
    LatentExtractor,
    RewardConvention,
    convention_rewards,
    offline_rl_targets,
)
from lerobot_rl2.data.inputs import dataset_fingerprint

logger = logging.getLogger(__name__)


@dataclass
class ExtractLatentsConfig:
    repo_id: str = ""  # source dataset (Hub id, or any name with --root)
    root: str | None = None
    base_policy_path: str = ""
    base_policy_revision: str | None = None
    base_dtype: str = "auto"  # the base's precision, as --policy.base_dtype (auto / float32 / bfloat16)
    output_dir: str = ""
    output_repo_id: str | None = None  # default: <repo_id>_rl2_latents
    work_dir: str | None = None  # default: <output_dir>.parts
    latent: LatentConfig = field(default_factory=LatentConfig)
    horizon: int = 4  # H of the steering head (chunked TD)
    discount: float = 0.99
    rewards: RewardConvention = field(default_factory=RewardConvention)
    batch_size: int = 32
    num_workers: int = 0
    seed: int = 0
    device: str | None = None
    # false: leave the camera columns out of the derived dataset. Training the steering head from stored latents
    # never reads images, and LeRobot decodes every camera of every queried row (~10x slower data loading)
    keep_images: bool = True
    stop_after_batches: int | None = None  # testing aid: SIGKILL this process after N new batches


class ExtractionError(ValueError):
    """The dataset and the base VLA do not fit together, or an output was made from other inputs."""


IDENTITY_FILE = "rl2_identity.json"  # in the work dir: what its batches were computed from
# settings that change a batch's boundaries but not a finished dataset's values
BATCHING = ("batch_size",)
# where the base lies: its weights' fingerprint is compared instead, so a moved run (or base) keeps its latents
LOCATION = ("base_policy_path",)


def extraction_identity(cfg: ExtractLatentsConfig, dataset_root: Path, base_dir: Path) -> dict:
    """What the latents depend on: the source dataset, the base's weights and every setting that changes a value
    (or, ``batch_size``, a batch boundary of the work dir)."""
    from lerobot_rl2.bases.loading import weights_fingerprint

    return {"source_repo_id": cfg.repo_id, "source_fingerprint": dataset_fingerprint(dataset_root),
            "base_policy_path": cfg.base_policy_path, "base_policy_revision": cfg.base_policy_revision,
            "base_fingerprint": weights_fingerprint(base_dir), "latent": asdict(cfg.latent), "horizon": cfg.horizon,
            "discount": cfg.discount, "rewards": asdict(cfg.rewards), "seed": cfg.seed, "keep_images": cfg.keep_images,
            "batch_size": cfg.batch_size,
            **({"base_dtype": cfg.base_dtype} if cfg.base_dtype != "auto" else {})}  # fmt: skip


def check_identity(stored: dict, now: dict, where: Path, what: str, ignore: tuple[str, ...] = ()) -> None:
    """Refuse to resume or reuse ``where`` (``what`` it holds) unless it was made from ``now``'s inputs."""
    diff = [f"{k}: {stored.get(k)!r} there, {v!r} now" for k, v in now.items() if k not in ignore and
            stored.get(k) != v]  # fmt: skip
    if diff:
        raise ExtractionError(
            f"{where} holds {what} made from other inputs or settings ({'; '.join(diff)}). Re-run with the same "
            f"ones, or give another --output_dir (or delete {where} to start over)."
        )


def check_compatibility(ds_features: dict, base_cfg) -> None:
    """Clear errors for missing cameras, state / action shape mismatches between dataset and base."""
    from lerobot.configs.types import FeatureType
    from lerobot.utils.constants import ACTION

    for key, ft in base_cfg.input_features.items():
        if key not in ds_features:
            cams = sorted(k for k, v in ds_features.items() if v.get("dtype") in ("image", "video"))
            raise ExtractionError(
                f"The base VLA needs {key!r} but the dataset has no such column (its cameras: {cams}). "
                "Use a dataset recorded with the same camera names, or rename the columns first."
            )
        if ft.type is not FeatureType.VISUAL and tuple(ds_features[key]["shape"]) != tuple(ft.shape):
            raise ExtractionError(
                f"Feature {key!r}: the dataset has shape {tuple(ds_features[key]['shape'])}, the base expects "
                f"{tuple(ft.shape)}."
            )
    base_a = tuple(base_cfg.output_features[ACTION].shape)
    ds_a = tuple(ds_features.get(ACTION, {}).get("shape", ()))
    if ds_a != base_a:
        raise ExtractionError(f"Action dim mismatch: the dataset's action has shape {ds_a}, the base outputs {base_a}.")


def _batch_file(work: Path, k: int) -> Path:
    return work / f"batch-{k:06d}.safetensors"


def compute_batches(cfg: ExtractLatentsConfig, dataset, extractor: LatentExtractor, work: Path) -> None:
    """Compute this process's missing batches (resumable, shard-aware)."""
    from accelerate import PartialState

    state = PartialState()
    n = len(dataset)
    n_batches = (n + cfg.batch_size - 1) // cfg.batch_size
    mine = [k for k in range(n_batches) if k % state.num_processes == state.process_index]
    todo = [k for k in mine if not _batch_file(work, k).exists()]
    bar = tqdm(total=len(mine), initial=len(mine) - len(todo), desc=f"latents [{state.process_index}]",
               disable=not state.is_local_main_process and state.num_processes > 1)  # fmt: skip
    for new, k in enumerate(todo, start=1):
        idx = list(range(k * cfg.batch_size, min(n, (k + 1) * cfg.batch_size)))
        frames = [dataset[i] for i in idx]
        batch = torch.utils.data.default_collate(frames)
        latent, base_action = extractor(batch, idx)
        tmp = work / f".tmp-{k:06d}-{os.getpid()}.safetensors"
        save_file(
            {"index": torch.tensor(idx), "latent": latent.cpu().contiguous(), "base_action": base_action.cpu()},
            str(tmp),
        )
        os.replace(tmp, _batch_file(work, k))  # atomic: a batch file is complete or absent
        bar.update(1)
        if cfg.stop_after_batches is not None and new >= cfg.stop_after_batches:
            os.kill(os.getpid(), signal.SIGKILL)  # simulate a hard kill (tests)
    bar.close()
    state.wait_for_everyone()


def _gather_batches(work: Path, n: int, latent_dim: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Latents (n, latent_dim) and base action chunks (n, ...) of all batch files in ``work``; RuntimeError unless
    each of the ``n`` frames is in exactly one batch."""
    latents = np.full((n, latent_dim), np.nan, dtype=np.float32)
    chunk = None
    seen = np.zeros(n, dtype=np.int64)
    for f in sorted(work.glob("batch-*.safetensors")):
        part = load_file(str(f))
        idx = part["index"].numpy()
        seen[idx] += 1
        latents[idx] = part["latent"].numpy()
        if chunk is None:
            chunk = np.zeros((n, *part["base_action"].shape[1:]), dtype=np.float32)
        chunk[idx] = part["base_action"].numpy()
    if (seen != 1).any():
        bad = np.flatnonzero(seen != 1)
        raise RuntimeError(f"{len(bad)} frames missing or duplicated in {work} (e.g. {bad[:5].tolist()}); re-run.")
    return latents, chunk


def rollout_columns(dataset) -> list[str] | None:
    """The columns of an ``rl2-collect-rollouts`` dataset that its derived dataset leaves out (its latents of the
    last replanning step, the env's reward and labels: the derived dataset gets the demos' columns), or None when
    ``dataset`` is not one."""
    from lerobot.utils.constants import DONE, REWARD

    from lerobot_rl2.data.rollouts import META

    if not (Path(dataset.root) / "meta" / META).is_file():
        return None
    own = (RL2_PREFIX, "rl2.", REWARD, DONE, "next.success")
    return [k for k in dataset.meta.features if k.startswith(own)]


def _rewards(cfg: ExtractLatentsConfig, dataset, episode_index: np.ndarray) -> tuple[np.ndarray, np.ndarray, str, dict]:
    """Per-frame reward and done: the dataset's own columns when it has both, else ``cfg.rewards``' convention (always
    for rollouts, with their success labels: the env's reward has another scale than the demos' convention). Also
    where they came from, and the columns to add (the convention's, or none)."""
    from lerobot.utils.constants import DONE, REWARD

    from lerobot_rl2.data.rollouts import EPISODE_SUCCESS

    hf, features = dataset.hf_dataset, dataset.meta.features
    success = None
    if rollout_columns(dataset) is not None:
        success = np.asarray(hf[EPISODE_SUCCESS]).reshape(-1).astype(bool)
    elif REWARD in features and DONE in features:
        reward = np.asarray(hf[REWARD], dtype=np.float32).reshape(-1)
        done = np.asarray(hf[DONE]).reshape(-1).astype(bool)
        return reward, done, "dataset", {}
    reward, done = convention_rewards(episode_index, cfg.rewards, success)
    extra = {
        REWARD: (reward.reshape(-1, 1), {"dtype": "float32", "shape": [1], "names": None}),
        DONE: (done.reshape(-1, 1), {"dtype": "bool", "shape": [1], "names": None}),
    }
    source = f"convention {asdict(cfg.rewards)}" + ("" if success is None else ", failed rollouts never terminal")
    return reward, done, source, extra


def _rl2_features(latents: np.ndarray, chunk: np.ndarray, targets: dict, latent_dim: int) -> dict:
    """The ``rl2.*`` columns to add, as ``modify_features`` takes them: ``{name: (values, feature)}``."""
    n = len(latents)
    return {
        LATENT: (latents, {"dtype": "float32", "shape": [latent_dim], "names": None}),
        NEXT_LATENT: (targets[NEXT_LATENT], {"dtype": "float32", "shape": [latent_dim], "names": None}),
        CHUNK_REWARD: (targets[CHUNK_REWARD], {"dtype": "float32", "shape": [1], "names": None}),
        NEXT_MASK: (targets[NEXT_MASK], {"dtype": "float32", "shape": [1], "names": None}),
        # flattened: LeRobot's stats code cannot handle 2-D columns; the shape is in meta/rl2_latents.json
        BASE_ACTION: (
            chunk.reshape(n, -1),
            {"dtype": "float32", "shape": [int(np.prod(chunk.shape[1:]))], "names": None},
        ),
    }


def assemble(cfg: ExtractLatentsConfig, dataset, work: Path, latent_dim: int, out: Path, identity: dict) -> Path:
    """Gather all batches (each frame exactly once) and write the derived dataset with recomputed stats."""
    from lerobot.datasets.dataset_tools import modify_features, recompute_stats

    latents, chunk = _gather_batches(work, len(dataset), latent_dim)
    episode_index = np.asarray(dataset.hf_dataset["episode_index"]).reshape(-1)
    reward, done, source, extra = _rewards(cfg, dataset, episode_index)
    targets = offline_rl_targets(latents, reward, done, episode_index, cfg.horizon, cfg.discount)
    new_features = {**_rl2_features(latents, chunk, targets, latent_dim), **extra}
    repo_id = cfg.output_repo_id or f"{cfg.repo_id}_rl2_latents"
    cameras = [k for k, ft in dataset.meta.features.items() if ft.get("dtype") in ("image", "video")]
    dropped = [] if cfg.keep_images else cameras
    own = rollout_columns(dataset)
    if own:  # LeRobot adds no column a dataset has: leave the rollouts' own out first, in a dataset beside ``out``
        plain = out.with_name(out.name + ".plain")
        shutil.rmtree(plain, ignore_errors=True)
        dataset = modify_features(dataset, remove_features=own + dropped, output_dir=plain, repo_id=repo_id)
        dropped = []
    new_ds = modify_features(dataset, add_features=new_features, remove_features=dropped or None, output_dir=out,
                             repo_id=repo_id)  # fmt: skip
    if own:
        shutil.rmtree(plain)
    recompute_stats(new_ds)
    meta = {
        "identity": identity,
        "source_repo_id": cfg.repo_id,
        "base_policy_path": cfg.base_policy_path,
        "base_policy_revision": cfg.base_policy_revision,
        "latent": asdict(cfg.latent),
        "latent_dim": latent_dim,
        "base_action_shape": list(chunk.shape[1:]),
        "horizon": cfg.horizon,
        "discount": cfg.discount,
        "reward_source": source,
        "seed": cfg.seed,
        "cameras_dropped": dropped,
    }
    (out / "meta" / META_FILE).write_text(json.dumps(meta, indent=2))
    return out


def _claim_work_dir(work: Path, identity: dict) -> Path:
    """``work``, made or resumed for ``identity``: batches of other inputs, or of unknown origin, are refused."""
    work.mkdir(parents=True, exist_ok=True)
    if (work / IDENTITY_FILE).is_file():
        stored = json.loads((work / IDENTITY_FILE).read_text())
        check_identity(stored, identity, work, "latent batches", ignore=LOCATION)
    elif any(work.glob("batch-*.safetensors")):
        raise ExtractionError(f"{work} holds latent batches of unknown origin (no {IDENTITY_FILE}): delete it to "
                              "start over, or give another --work_dir")  # fmt: skip
    else:
        (work / IDENTITY_FILE).write_text(json.dumps(identity, indent=2))
    return work


def run(cfg: ExtractLatentsConfig) -> Path:
    from accelerate import PartialState

    from lerobot_rl2.bases.loading import load_base_config, load_base_policy, load_base_processors
    from lerobot_rl2.configuration_rl2 import BASE_DTYPES
    from lerobot_rl2.data.inputs import check_writable, open_dataset

    for name in ("repo_id", "base_policy_path", "output_dir"):
        if not getattr(cfg, name):
            raise SystemExit(f"rl2-extract-latents: --{name} is required")
    if cfg.base_dtype not in BASE_DTYPES:
        raise SystemExit(f"rl2-extract-latents: --base_dtype={cfg.base_dtype!r}: choose one of {list(BASE_DTYPES)}")
    check_writable(cfg.output_dir, "--output_dir")
    out = Path(cfg.output_dir)
    if out.exists() and any(out.iterdir()) and not (out / "meta" / META_FILE).is_file():
        raise SystemExit(f"{out} exists and was not written by rl2-extract-latents; choose another --output_dir")
    state = PartialState()
    dataset = open_dataset(cfg.repo_id, cfg.root, "--root")
    base_cfg, base_dir = load_base_config(cfg.base_policy_path, cfg.base_policy_revision)
    identity = extraction_identity(cfg, Path(dataset.root), base_dir)
    if (out / "meta" / META_FILE).is_file():
        stored = json.loads((out / "meta" / META_FILE).read_text()).get("identity", {})
        check_identity(stored, identity, out, "rl2 latents", ignore=BATCHING + LOCATION)
        print(f"{out} already complete (same inputs); nothing to do")
        return out
    if rollout_columns(dataset) is not None and not any(
        ft.get("dtype") in ("image", "video") for ft in dataset.meta.features.values()
    ):
        raise ExtractionError(f"{dataset.root} holds rollouts without camera frames: collect them with "
                              "`rl2-collect-rollouts --keep_images=true` to extract their latents")  # fmt: skip
    check_compatibility(dataset.meta.features, base_cfg)
    device = cfg.device or str(state.device)
    policy, base_dir = load_base_policy(cfg.base_policy_path, cfg.base_policy_revision, device=device,
                                        dtype=cfg.base_dtype)  # fmt: skip
    pre, post = load_base_processors(base_dir)
    extractor = LatentExtractor(policy, pre, post, cfg.latent, seed=cfg.seed)
    work = _claim_work_dir(Path(cfg.work_dir or f"{out}.parts"), identity)
    (work / "config.json").write_text(json.dumps(draccus.encode(cfg), indent=2, default=str))
    compute_batches(cfg, dataset, extractor, work)
    if state.is_main_process:
        # assemble next to the output and rename at the end: an interrupted assembly leaves no half dataset
        staging = out.with_name(out.name + ".assembling")
        if staging.exists():
            shutil.rmtree(staging)
        staging.parent.mkdir(parents=True, exist_ok=True)
        assemble(cfg, dataset, work, extractor.latent_dim, staging, identity)
        if out.exists():
            out.rmdir()
        os.replace(staging, out)
        print(f"derived dataset with rl2 latents: {out} ({len(dataset)} frames, latent dim {extractor.latent_dim})")
    state.wait_for_everyone()
    return out


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    run(draccus.parse(ExtractLatentsConfig))


if __name__ == "__main__":
    main()

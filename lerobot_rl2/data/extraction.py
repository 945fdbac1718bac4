"""Latents for offline RL: the frozen base's action-expert features for every frame of a dataset.

:class:`LatentExtractor` turns a batch of frames (as LeRobot's dataloader yields them) into the
aggregated latent (``--policy.latent.*``) and the base's own action chunk, with per-frame deterministic
noise, so that ``rl2-extract-latents`` (precomputed columns) and training on the fly give the same
values. :func:`offline_rl_targets` derives chunked-TD quantities from per-frame rewards.

Column names written to a derived dataset. They start with ``observation.rl2.`` because LeRobot's
processor pipelines carry only ``observation.*`` / ``action`` / a few fixed keys through to the policy;
:class:`~lerobot_rl2.modeling_rl2.RL2Policy` removes them from its input features, so they are never
normalized and never expected from an environment:

- ``observation.rl2.latent`` (D,) — latent of the frame, prompt = the frame's task;
- ``observation.rl2.next_latent`` (D,) — latent H frames later in the same episode (clamped to its end);
- ``observation.rl2.chunk_reward`` (1,) — Σ_{i<H} γ^i r_{t+i}, stopping after the first terminal;
- ``observation.rl2.next_mask`` (1,) — 0 if a terminal falls inside the chunk (no bootstrap), else 1;
- ``observation.rl2.base_action`` (chunk · action_dim,) — the base's own sampled chunk in robot units, flattened
  (LeRobot's stats code rejects 2-D columns; the shape is in ``meta/rl2_latents.json``);
- ``next.reward`` / ``next.done`` — only when the source has none: −1 per step, 0 and terminal on the
  last ``terminal_steps`` frames of each episode (the V-GPS / RL2 convention).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.utils.constants import DONE, REWARD
from torch import Tensor

from lerobot_rl2.bases.flow import CandidateSampler
from lerobot_rl2.bases.latents import aggregate_latents, latent_dim
from lerobot_rl2.configuration_rl2 import LatentConfig

RL2_PREFIX = "observation.rl2."
LATENT = RL2_PREFIX + "latent"
NEXT_LATENT = RL2_PREFIX + "next_latent"
CHUNK_REWARD = RL2_PREFIX + "chunk_reward"
NEXT_MASK = RL2_PREFIX + "next_mask"
BASE_ACTION = RL2_PREFIX + "base_action"
META_FILE = "rl2_latents.json"  # in <dataset>/meta/: how the columns were made


def frame_noise(indices: Tensor | list[int], shape: tuple[int, int], seed: int) -> Tensor:
    """Flow noise that depends only on (seed, global frame index): identical across batchings/shards."""
    out = [torch.randn(shape, generator=torch.Generator().manual_seed(seed * 1_000_003 + int(i))) for i in indices]
    return torch.stack(out)


class LatentExtractor:
    """Frames → (latent, base action chunk) with the frozen base. One candidate per frame, its own task."""

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, latent_cfg: LatentConfig, seed: int = 0):
        self.sampler = CandidateSampler(
            policy, preprocessor, postprocessor, keep_state_token=not latent_cfg.drop_state_token
        )
        self.cfg = latent_cfg
        self.seed = seed
        self.latent_dim = self.feature_dim(latent_cfg)

    def feature_dim(self, cfg: LatentConfig) -> int:
        """Size of this base's latent aggregated with ``cfg`` (e.g. the detector's own step aggregation)."""
        a = self.sampler.adapter
        tokens = a.chunk_size + (1 if getattr(a, "keep_state_token", False) else 0)
        return latent_dim(cfg, a.latent_width, a.num_steps, tokens)

    @torch.no_grad()
    def __call__(self, batch: dict[str, Any], indices: Tensor | list[int]) -> tuple[Tensor, Tensor]:
        """Returns ``latent`` (B, D) and ``base_action`` (B, chunk, action_dim) in robot units."""
        a = self.sampler.adapter
        tasks = batch["task"]
        if isinstance(tasks, str):
            tasks = [tasks]
        noise = frame_noise(indices, (a.chunk_size, a.max_action_dim), self.seed)
        cands = self.sampler.sample(batch, [[t] for t in tasks], 1, noise=noise)
        latent = aggregate_latents(cands.latents[:, :, 0, 0], self.cfg)
        return latent.float(), cands.actions[:, 0, 0].float()


@dataclass
class RewardConvention:
    """Rewards when the dataset has no ``next.reward``: ``step_reward`` everywhere but the last
    ``terminal_steps`` frames of each episode, which get ``final_reward`` and are terminal."""

    step_reward: float = -1.0
    final_reward: float = 0.0
    terminal_steps: int = 3


def _episode_runs(episode_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) frame of each episode's run of frames; an episode split over two runs is an error."""
    episode_index = np.asarray(episode_index)
    if len(episode_index) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    starts = np.r_[0, np.flatnonzero(np.diff(episode_index) != 0) + 1]
    ids = episode_index[starts]
    if len(np.unique(ids)) != len(ids):
        ep = next(e for e in ids if np.count_nonzero(ids == e) > 1)
        raise ValueError(f"episode {ep} is not contiguous in the dataset; cannot build chunked targets")
    return starts, np.r_[starts[1:], len(episode_index)] - 1


def convention_rewards(
    episode_index: np.ndarray, conv: RewardConvention, success: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (reward, done) for frames in global order, from episode membership only. ``success``: per frame,
    whether its episode succeeded (None: every episode did, as demos do); a failed episode gets ``step_reward`` on
    every frame and no terminal, so its last chunks bootstrap as a time limit does."""
    n = len(episode_index)
    reward = np.full(n, conv.step_reward, dtype=np.float32)
    done = np.zeros(n, dtype=bool)
    if conv.terminal_steps > 0:
        for first, last in zip(*_episode_runs(episode_index), strict=True):
            if success is not None and not success[first]:
                continue
            tail = slice(max(first, last + 1 - conv.terminal_steps), last + 1)
            reward[tail], done[tail] = conv.final_reward, True
    return reward, done


def episode_ends(episode_index: np.ndarray) -> np.ndarray:
    """Per frame (global order, episodes contiguous), the index of its episode's last frame."""
    ends = np.empty(len(episode_index), dtype=np.int64)
    for first, last in zip(*_episode_runs(episode_index), strict=True):
        ends[first : last + 1] = last
    return ends


def chunked_td(reward: np.ndarray, done: np.ndarray, ep_end: np.ndarray, index: np.ndarray, horizon: int,
               discount: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The chunked-TD quantities of the frames ``index``, the one implementation (offline extraction and
    ``--policy.latent_source=base`` both call it). ``reward`` / ``done``: per frame of the dataset (global order);
    ``ep_end``: per frame, the index of its episode's last frame.

    Returns ``Σ_{i<H} γ^i r_{t+i}`` up to and including the first terminal and never past the episode's end, the
    bootstrap mask (0 once a terminal is reached inside the chunk) and the index of the frame H later, clamped to
    the episode."""
    index = np.asarray(index, dtype=np.int64)
    end = np.asarray(ep_end, dtype=np.int64)[index]
    total = np.zeros(len(index), dtype=np.float64)
    mask = np.ones(len(index), dtype=np.float32)
    running = np.ones(len(index), dtype=bool)
    for i in range(horizon):
        j = np.minimum(index + i, end)
        inside = running & (index + i <= end)
        total += np.where(inside, (discount**i) * np.asarray(reward, dtype=np.float64)[j], 0.0)
        terminal = inside & np.asarray(done, dtype=bool)[j]
        mask[terminal] = 0.0
        running = inside & ~terminal
    return total.astype(np.float32), mask, np.minimum(index + horizon, end)


def offline_rl_targets(
    latents: np.ndarray, reward: np.ndarray, done: np.ndarray, episode_index: np.ndarray, horizon: int, discount: float
) -> dict[str, np.ndarray]:
    """Chunked-TD columns for every frame (global order; episodes contiguous), by :func:`chunked_td`:
    the latent at t+H (clamped in-episode), the chunk's discounted reward and the bootstrap mask."""
    ends = episode_ends(episode_index)
    chunk_reward, next_mask, next_index = chunked_td(reward, done, ends, np.arange(len(reward)), horizon, discount)
    return {NEXT_LATENT: latents[next_index], CHUNK_REWARD: chunk_reward[:, None], NEXT_MASK: next_mask[:, None]}


def check_latent_columns(meta: Any, config: Any, latent_dim: int, base_dir: Path, missing_hint: str) -> None:
    """Training from rl2.* columns (``meta``: the dataset's LeRobot metadata): they must exist, come from the weights
    at ``base_dir`` and match ``config``'s latent / horizon / discount and ``latent_dim``. ``missing_hint`` says what
    to do when they are absent (it depends on the base)."""
    import json

    from lerobot_rl2.bases.loading import weights_fingerprint

    missing = [k for k in (LATENT, NEXT_LATENT, CHUNK_REWARD, NEXT_MASK) if k not in meta.features]
    if missing:
        raise ValueError(f"The dataset has no {missing} columns. {missing_hint}")
    meta_file = Path(meta.root) / "meta" / META_FILE
    if not meta_file.is_file():
        return
    made = json.loads(meta_file.read_text())
    want = {"latent": vars(config.latent), "horizon": config.steering.horizon, "discount": config.steering.discount,
            "latent_dim": latent_dim}  # fmt: skip
    got = {k: made.get(k) for k in want}
    if got != want:
        raise ValueError(
            f"The dataset's rl2 latents were extracted with {got}, but this policy is configured for {want}. "
            "Re-run rl2-extract-latents with matching --latent.* / --horizon / --discount."
        )
    made_from, here = made.get("identity", {}).get("base_fingerprint"), weights_fingerprint(base_dir)
    where = meta_file.parent.parent
    if made_from is None:
        raise ValueError(
            f"The dataset's rl2 latents ({where}) carry no record of the base weights they came from (written by an "
            f"older rl2-extract-latents): extract them again with `rl2-extract-latents "
            f"--base_policy_path={config.base_policy_path}`."
        )
    if made_from != here:
        raise ValueError(
            f"The dataset's rl2 latents ({where}) were extracted from the base {made.get('base_policy_path')!r} "
            f"(weights fingerprint {made_from}), and this policy's base {config.base_policy_path!r} has fingerprint "
            f"{here}: a head trained on them would steer another VLA. Extract latents with `rl2-extract-latents "
            f"--base_policy_path={config.base_policy_path}`, or set --policy.base_policy_path to the base they came "
            "from."
        )


def td_table(meta: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame of a LeRobot dataset (``meta``: its metadata): reward and done — the dataset's own ``next.reward`` /
    ``next.done`` where it has them, else the V-GPS/RL² convention, as rl2-extract-latents decides — and its
    episode's last frame: what :func:`chunked_td` reads when latents are computed on the fly."""
    episode_index = np.empty(int(max(meta.episodes["dataset_to_index"])), dtype=np.int64)
    for e, (a, b) in enumerate(zip(meta.episodes["dataset_from_index"], meta.episodes["dataset_to_index"],
                                   strict=True)):  # fmt: skip
        episode_index[int(a) : int(b)] = e
    if REWARD in meta.features:
        reward, done = reward_columns(Path(meta.root), len(episode_index))
    else:
        reward, done = convention_rewards(episode_index, RewardConvention())
    return reward, done, episode_ends(episode_index)


def reward_columns(root: Path, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``next.reward`` / ``next.done`` of every frame of the dataset at ``root``, by frame index."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").rglob("*.parquet"))
    names = set(pq.read_schema(files[0]).names) if files else set()
    if DONE not in names:
        raise ValueError(f"{root} has {REWARD} but no {DONE}: chunked-TD targets need both (or neither: then the "
                         "RL² reward convention is used)")  # fmt: skip
    reward, done = np.zeros(n, dtype=np.float32), np.zeros(n, dtype=bool)
    for f in files:
        t = pq.read_table(f, columns=["index", REWARD, DONE]).to_pydict()
        idx = np.asarray(t["index"], dtype=np.int64)
        reward[idx] = np.asarray(t[REWARD], dtype=np.float32).reshape(len(idx), -1)[:, 0]
        done[idx] = np.asarray(t[DONE], dtype=bool).reshape(len(idx), -1)[:, 0]
    return reward, done

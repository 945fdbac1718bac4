"""A CoVer-style contrastive verifier small enough to train on a CPU on our sim demos.

Score = cosine(observation embedding, action embedding) / temperature:

- observation = front-camera image (a small CNN) + instruction (hashed word uni/bigrams, ``nn.EmbeddingBag``),
  fused by an MLP (CoVer: frozen SigLIP2 + text-aware attention pooling — not downloadable here);
- actions = the last ≤ ``history`` executed actions followed by the candidate's first ``chunk`` actions,
  left-padded and masked (CoVer pads with −5; a mask says the same without a magic value), each step
  ``Linear`` + learned position → ``nn.TransformerEncoder`` → mean over valid steps;
- training: symmetric InfoNCE with in-batch negatives plus hard negatives that share the positive's history
  (noisy copies of the true chunk and chunks of random other frames: without them the model matches the
  history to the image and ignores the candidate), instructions replaced by a random rephrase half the time
  (``--rephrases_path``), actions standardised with the dataset's mean / std (stored in the model);
- ranking (RoboMonkey-style, ``--candidate_frames``): at demo frames the rl2 policy's own P x S candidates of one
  replanning step (plain and composed; :func:`sample_base_candidates`) are ranked by their distance to the demo
  chunk, and a listwise loss (:meth:`ContrastiveVerifierModel.ranking_loss`) teaches the order. InfoNCE alone only
  separates the demo chunk from easy negatives; at inference every candidate is a plausible base sample.

:func:`top1_accuracy` is the held-out test of the InfoNCE part: the true chunk must out-score perturbed copies of
itself and chunks of other tasks. :func:`candidate_ranking` is the test that matters at inference: on held-out
episodes, how close the verifier's pick among the base's candidates is to the demo chunk, against chance and the
oracle. ``rl2-train-verifier`` trains, reports it and installs the model in an rl2 checkpoint
(``--policy.verifier.type=contrastive``), where it is saved / pushed / pulled with the other heads.
"""

from __future__ import annotations

import itertools
import math
import random
import zlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F  # noqa: N812

from lerobot_rl2.configuration_rl2 import VerifierConfig

TEXT_BUCKETS = 4096


def hash_tokens(text: str, buckets: int = TEXT_BUCKETS) -> list[int]:
    """Word unigrams and bigrams of the lower-cased instruction, hashed (crc32: stable across runs)."""
    words = "".join(c if c.isalnum() else " " for c in text.lower()).split()
    grams = words + [f"{a} {b}" for a, b in itertools.pairwise(words)]
    return [zlib.crc32(g.encode()) % buckets for g in grams] or [0]


class ContrastiveVerifierModel(nn.Module):
    def __init__(self, cfg: VerifierConfig, action_dim: int):
        super().__init__()
        d = cfg.contrastive_dim
        self.image_size, self.history, self.chunk = cfg.contrastive_image_size, cfg.contrastive_history, cfg.chunk
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.GELU(), nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.GELU(), nn.AdaptiveAvgPool2d(2), nn.Flatten(),
            nn.Linear(256, d),
        )  # fmt: skip
        self.text = nn.EmbeddingBag(TEXT_BUCKETS, d, mode="mean")
        self.fuse = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.LayerNorm(d), nn.Linear(d, d))
        self.action_in = nn.Linear(action_dim, d)
        self.position = nn.Parameter(torch.zeros(self.history + self.chunk, d))
        layer = nn.TransformerEncoderLayer(d, nhead=4, dim_feedforward=2 * d, dropout=0.0, batch_first=True)
        self.action_encoder = nn.TransformerEncoder(layer, num_layers=2, enable_nested_tensor=False)
        self.action_out = nn.Linear(d, d)
        self.log_inv_temperature = nn.Parameter(torch.tensor(math.log(1 / 0.07)))
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))

    # ------------------------------------------------------------------------------------ embeddings
    def embed_observation(self, images: Tensor, instructions: list[str]) -> Tensor:
        """``images`` (B, 3, H, W) in [0, 1], one instruction each → (B, d) unit vectors."""
        x = F.interpolate(images.float(), size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        ids = [hash_tokens(t) for t in instructions]
        offsets = torch.tensor([0, *np.cumsum([len(i) for i in ids])[:-1]], device=x.device)
        flat = torch.tensor([j for i in ids for j in i], device=x.device)
        z = self.fuse(torch.cat([self.cnn(x * 2 - 1), self.text(flat, offsets)], -1))
        return F.normalize(z, dim=-1)

    def embed_actions(self, history: Tensor | None, chunks: Tensor, history_len: Tensor | None = None) -> Tensor:
        """``history`` (N, h, A) executed actions, left-padded, of which the last ``history_len`` (N,) are valid
        (all of them when None; h may be 0 or the history None); ``chunks`` (N, ≥chunk, A); robot units
        → (N, d) unit vectors."""
        n = chunks.shape[0]
        c = chunks[:, : self.chunk]
        if history is None or history.shape[1] == 0:
            history, history_len = c[:, :0], torch.zeros(n, dtype=torch.long, device=c.device)
        history = history[:, -self.history :].to(c)
        if history_len is None:
            history_len = torch.full((n,), history.shape[1], device=c.device)
        history_len = history_len.to(c.device).clamp(max=history.shape[1])
        seq = torch.cat([history, c], 1)
        pad = self.history + self.chunk - seq.shape[1]
        seq = F.pad((seq - self.action_mean) / self.action_std, (0, 0, pad, 0))
        first_valid = self.history - history_len  # per row
        valid = torch.arange(seq.shape[1], device=seq.device).expand(n, -1) >= first_valid.unsqueeze(1)
        z = self.action_encoder(self.action_in(seq) + self.position, src_key_padding_mask=~valid)
        z = (z * valid.unsqueeze(-1)).sum(1) / valid.sum(1, keepdim=True)
        return F.normalize(self.action_out(z), dim=-1)

    def similarity(self, obs_emb: Tensor, act_emb: Tensor) -> Tensor:
        return obs_emb @ act_emb.T

    def candidate_similarity(self, obs: Tensor, history: Tensor, history_len: Tensor | None, candidates: Tensor
                             ) -> Tensor:  # fmt: skip
        """Cosine of each observation embedding ``obs`` (B, d) with its own K ``candidates`` (B, K, chunk, A), all
        after that observation's ``history`` → (B, K)."""
        b, k = candidates.shape[:2]
        act = self.embed_actions(history.repeat_interleave(k, 0), candidates.flatten(0, 1),
                                 None if history_len is None else history_len.repeat_interleave(k, 0))  # fmt: skip
        return (obs.unsqueeze(1) * act.reshape(b, k, -1)).sum(-1)

    def loss(self, images: Tensor, instructions: list[str], history: Tensor, chunks: Tensor,
             history_len: Tensor | None = None, hard_negatives: Tensor | None = None) -> Tensor:  # fmt: skip
        """Symmetric InfoNCE; the i-th observation's positive is the i-th action sequence, its negatives the other
        sequences of the batch and, if given, ``hard_negatives`` (B, K, chunk, A): other chunks after the *same*
        history (without them the model can match the history to the image and ignore the candidate)."""
        b = chunks.shape[0]
        obs = self.embed_observation(images, instructions)
        act = self.embed_actions(history, chunks, history_len)
        scale = self.log_inv_temperature.exp().clamp(max=100.0)
        logits = self.similarity(obs, act) * scale
        target = torch.arange(b, device=logits.device)
        col_loss = F.cross_entropy(logits.T, target)
        if hard_negatives is not None:
            hard = self.candidate_similarity(obs, history, history_len, hard_negatives) * scale  # (B, K)
            logits = torch.cat([logits, hard], 1)
        return (F.cross_entropy(logits, target) + col_loss) / 2

    def ranking_loss(self, images: Tensor, instructions: list[str], history: Tensor, history_len: Tensor | None,
                     candidates: Tensor, distances: Tensor, temperature: float = 0.5) -> Tensor:  # fmt: skip
        """Listwise (ListNet) ranking of the base's own ``candidates`` (B, K, chunk, A) at a demo frame by their
        ``distances`` (B, K) to the demo chunk: the scores' softmax is fit to ``softmax(-z / temperature)``, z the
        per-frame standardised distance. The demo chunk itself is not in the list on purpose: it differs from
        every base sample in style (the expert's jitter), which a model would learn instead of telling good
        samples from bad ones."""
        obs = self.embed_observation(images, instructions)
        scale = self.log_inv_temperature.exp().clamp(max=100.0)
        pred = F.log_softmax(self.candidate_similarity(obs, history, history_len, candidates) * scale, -1)
        z = (distances - distances.mean(1, keepdim=True)) / distances.std(1, keepdim=True).clamp(min=1e-6)
        return -(F.softmax(-z / temperature, -1) * pred).sum(-1).mean()


# ------------------------------------------------------------------------------------------- data
@dataclass
class VerifierExamples:
    """Per frame: image (N, 3, H, W) uint8, instruction, history (N, h, A) with its valid length, chunk (N, c, A),
    episode and task ids."""

    images: Tensor
    instructions: list[str]
    history: Tensor
    history_len: Tensor
    chunks: Tensor
    episode: np.ndarray
    index: np.ndarray | None = None  # dataset row of each example
    # the base's own candidates at each frame, (N, K, chunk, A) robot units (:func:`sample_base_candidates`), and
    # their distance to the demo's chunk (N, K); None where not sampled
    candidates: Tensor | None = None
    distances: Tensor | None = None

    def __len__(self) -> int:
        return len(self.instructions)

    def take(self, idx: np.ndarray) -> VerifierExamples:
        """The examples at positions ``idx``."""
        t = torch.as_tensor(idx, dtype=torch.long)
        opt = lambda x: None if x is None else x[idx if isinstance(x, np.ndarray) else t]  # noqa: E731
        return VerifierExamples(images=self.images[t], instructions=[self.instructions[i] for i in idx],
                                history=self.history[t], history_len=self.history_len[t], chunks=self.chunks[t],
                                episode=self.episode[idx], index=opt(self.index), candidates=opt(self.candidates),
                                distances=opt(self.distances))  # fmt: skip


def examples_from_dataset(ds, camera: str, history: int, chunk: int) -> VerifierExamples:
    """Every frame with a full chunk ahead, from a LeRobotDataset of demonstrations (tqdm: images are decoded)."""
    from tqdm import tqdm

    col = ds.hf_dataset.with_format(None)
    actions = torch.tensor(np.asarray(col["action"], dtype=np.float32))
    episode = np.asarray(col["episode_index"]).reshape(-1)
    task_index = np.asarray(col["task_index"]).reshape(-1)
    tasks = {int(i): str(t) for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"], strict=True)}
    keep = [i for i in range(len(episode)) if i + chunk <= len(episode) and episode[i + chunk - 1] == episode[i]]
    imgs, hist, hlen, chunks = [], [], [], []
    for i in tqdm(keep, desc="verifier examples", unit="frame"):
        img = ds[i][camera]
        imgs.append((img * 255).round().to(torch.uint8))
        start = i
        while start > 0 and i - start < history and episode[start - 1] == episode[i]:
            start -= 1
        h = actions[start:i]
        hlen.append(len(h))
        hist.append(F.pad(h, (0, 0, history - len(h), 0)))
        chunks.append(actions[i : i + chunk])
    return VerifierExamples(images=torch.stack(imgs), instructions=[tasks[int(task_index[i])] for i in keep],
                            history=torch.stack(hist), history_len=torch.tensor(hlen), chunks=torch.stack(chunks),
                            episode=episode[keep], index=np.asarray(keep))  # fmt: skip


class _CandidateRecorder:
    """A verifier that keeps the planner's candidates of a replanning step and scores them all alike."""

    actions: Tensor

    def score(self, inp) -> Tensor:
        self.actions = inp.actions
        return torch.zeros(inp.actions.shape[:3], device=inp.actions.device)


def chunk_distances(candidates: Tensor, chunks: Tensor, std: Tensor, steps: int) -> Tensor:
    """RMSE over the first ``steps`` actions, in units of the action ``std``, of ``candidates`` (N, K, c, A) to
    ``chunks`` (N, c, A) → (N, K)."""
    diff = (candidates[:, :, :steps] - chunks[:, None, :steps]) / std
    return diff.pow(2).mean((-1, -2)).sqrt()


@torch.no_grad()
def sample_base_candidates(policy, ds, ex: VerifierExamples, modes: tuple[str, ...] = ("rephrase", "compose_always"),
                           batch_size: int = 16, seed: int = 0) -> VerifierExamples:  # fmt: skip
    """``ex`` with the rl2 ``policy``'s own candidates at each frame of ``ds`` (the LeRobotDataset it came from):
    its P x S candidates of one replanning step, exactly as a verifier sees them at inference. Batches alternate
    over ``modes`` — plain base samples under the instruction and its rephrases (``rephrase``; the instruction
    repeated where the rephrase file lacks it) and samples composed with the steering head (``compose_always``).
    ``distances``: :func:`chunk_distances` to the demo chunk over the verifier's chunk (tqdm: the base samples)."""
    from torch.utils.data import default_collate
    from tqdm import tqdm

    from lerobot_rl2 import make_rl2_pre_post_processors
    from lerobot_rl2.data.rephrases import _key, prompts_for

    if ex.index is None:
        raise ValueError("the examples carry no dataset rows: build them with examples_from_dataset")
    cfg, planner = policy.config, policy._planner
    p = cfg.sampling.num_prompts
    pre, _ = make_rl2_pre_post_processors(cfg)
    keys = [*cfg.input_features, "task"]
    saved = cfg.mode, planner.verifier
    recorder = _CandidateRecorder()
    planner.verifier = recorder
    rephrases = policy._rephrases or {}
    torch.manual_seed(seed)
    out = []
    try:
        starts = range(0, len(ex), batch_size)
        for n, start in enumerate(tqdm(starts, desc="base candidates", unit="batch")):
            rows = ex.index[start : start + batch_size]
            batch = pre(default_collate([{k: ds[int(i)][k] for k in keys} for i in rows]))
            cfg.mode = modes[n % len(modes)]
            prompts = [prompts_for(rephrases, t, t, p) if _key(t) in rephrases else [t] * p for t in batch["task"]]
            planner.plan(batch, prompts, step=0)
            out.append(recorder.actions.flatten(1, 2).float().cpu())
    finally:
        cfg.mode, planner.verifier = saved
    candidates = torch.cat(out)[:, :, : ex.chunks.shape[1]]
    std = ex.chunks.reshape(-1, ex.chunks.shape[-1]).std(0).clamp(min=1e-3)
    steps = min(cfg.verifier.chunk, candidates.shape[2])
    ex.candidates, ex.distances = candidates, chunk_distances(candidates, ex.chunks, std, steps)
    return ex


@torch.no_grad()
def candidate_ranking(model: ContrastiveVerifierModel, ex: VerifierExamples, batch_size: int = 64
                      ) -> dict[str, float]:  # fmt: skip
    """Held-out test on the base's own candidates (``ex`` from :func:`sample_base_candidates`): how close the
    verifier's pick is to the demo chunk, against a random pick and the oracle's (the closest candidate), and the
    Spearman correlation of its scores with minus the distance. ``pick_regret`` = (pick − oracle) / (random −
    oracle): 0 is the oracle, 1 is chance."""
    model.eval()
    scores = []
    for start in range(0, len(ex), batch_size):
        sl = slice(start, start + batch_size)
        obs = model.embed_observation(ex.images[sl].float() / 255, ex.instructions[sl])
        scores.append(model.candidate_similarity(obs, ex.history[sl], ex.history_len[sl], ex.candidates[sl]))
    s, d = torch.cat(scores), ex.distances
    pick = d[torch.arange(len(d)), s.argmax(1)].mean().item()
    rand, oracle = d.mean().item(), d.min(1).values.mean().item()
    ranks = lambda x: x.argsort(1).argsort(1).float()  # noqa: E731 - continuous values: no ties
    rs, rd = ranks(s), ranks(-d)
    rs, rd = rs - rs.mean(1, keepdim=True), rd - rd.mean(1, keepdim=True)
    rho = (rs * rd).sum(1) / (rs.norm(dim=1) * rd.norm(dim=1)).clamp(min=1e-12)
    return {"rank_spearman": rho.mean().item(), "rank_pick_distance": pick, "rank_random_distance": rand,
            "rank_oracle_distance": oracle, "rank_pick_regret": (pick - oracle) / max(rand - oracle, 1e-12),
            "rank_n": len(d), "rank_candidates": int(ex.candidates.shape[1])}  # fmt: skip


def train_verifier(
    model: ContrastiveVerifierModel, ex: VerifierExamples, steps: int, batch_size: int = 64, lr: float = 1e-3,
    rephrases: dict[str, list[str]] | None = None, seed: int = 0, ranked: VerifierExamples | None = None,
    rank_weight: float = 1.0, rank_batch_size: int = 64,
) -> list[float]:  # fmt: skip
    """Adam on the InfoNCE loss, plus ``rank_weight`` x :meth:`~ContrastiveVerifierModel.ranking_loss` on
    ``rank_batch_size`` frames of ``ranked`` (examples with the base's candidates, :func:`sample_base_candidates`)
    when given; returns the loss curve."""
    from tqdm import trange

    from lerobot_rl2.data.rephrases import _key

    torch.manual_seed(seed)
    rng = random.Random(seed)
    model.action_mean.copy_(ex.chunks.reshape(-1, ex.chunks.shape[-1]).mean(0))
    model.action_std.copy_(ex.chunks.reshape(-1, ex.chunks.shape[-1]).std(0).clamp(min=1e-3))
    if ranked is not None and ranked.candidates is None:
        raise ValueError("`ranked` needs the base's candidates: sample them with sample_base_candidates")

    def instructions(data: VerifierExamples, idx: Tensor) -> list[str]:
        instr = [data.instructions[i] for i in idx.tolist()]
        if rephrases:
            instr = [rng.choice(rephrases.get(_key(t), [t])) if rng.random() < 0.5 else t for t in instr]
        return instr

    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    model.train()
    for _ in trange(steps, desc="verifier", unit="step"):
        idx = torch.randperm(len(ex))[:batch_size]
        chunks = ex.chunks[idx]
        sigma = (0.1 + 0.9 * torch.rand(len(idx), 2, 1, 1)) * model.action_std
        perturbed = chunks.unsqueeze(1) + sigma * torch.randn(len(idx), 2, *chunks.shape[1:])
        shuffled = ex.chunks[torch.randint(len(ex), (len(idx), 2))]
        hard = torch.cat([perturbed, shuffled], 1)
        loss = model.loss(ex.images[idx].float() / 255, instructions(ex, idx), ex.history[idx], chunks,
                          ex.history_len[idx], hard)  # fmt: skip
        if ranked is not None:
            r = torch.randperm(len(ranked))[:rank_batch_size]
            loss = loss + rank_weight * model.ranking_loss(
                ranked.images[r].float() / 255, instructions(ranked, r), ranked.history[r], ranked.history_len[r],
                ranked.candidates[r], ranked.distances[r],
            )  # fmt: skip
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


@torch.no_grad()
def top1_accuracy(model: ContrastiveVerifierModel, ex: VerifierExamples, n_perturbed: int = 4, n_wrong_task: int = 3,
                  noise: float = 0.5, seed: int = 0) -> dict[str, float]:  # fmt: skip
    """Held-out ranking test: per example, the true chunk vs ``n_perturbed`` copies with Gaussian noise
    (``noise`` x the dataset's action std) and ``n_wrong_task`` chunks of other instructions. Returns top-1
    accuracy against all of them, against each kind alone, and chance (1 / candidates)."""
    g = torch.Generator().manual_seed(seed)
    model.eval()
    instr = np.array(ex.instructions)
    hits = {"all": [], "perturbed": [], "wrong_task": []}
    for i in range(len(ex)):
        others = np.flatnonzero(instr != instr[i])
        if len(others) == 0:
            raise ValueError("top-1 evaluation needs demos of at least two tasks (wrong-task negatives)")
        true = ex.chunks[i : i + 1]
        pert = true + noise * model.action_std * torch.randn(n_perturbed, *true.shape[1:], generator=g)
        wrong = ex.chunks[others[torch.randint(len(others), (n_wrong_task,), generator=g).numpy()]]
        cands = torch.cat([true, pert, wrong])
        h = ex.history[i : i + 1].expand(len(cands), -1, -1)
        hl = ex.history_len[i : i + 1].expand(len(cands))
        s = model.similarity(model.embed_observation(ex.images[i : i + 1].float() / 255, [ex.instructions[i]]),
                             model.embed_actions(h, cands, hl))[0]  # fmt: skip
        hits["all"].append(bool(s[0] > s[1:].max()))
        hits["perturbed"].append(bool(s[0] > s[1 : 1 + n_perturbed].max()))
        hits["wrong_task"].append(bool(s[0] > s[1 + n_perturbed :].max()))
    out = {f"top1_{k}": float(np.mean(v)) for k, v in hits.items()}
    out |= {"chance_all": 1 / (1 + n_perturbed + n_wrong_task), "chance_perturbed": 1 / (1 + n_perturbed),
            "chance_wrong_task": 1 / (1 + n_wrong_task), "n": len(ex)}  # fmt: skip
    return out

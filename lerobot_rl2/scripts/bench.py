"""``rl2-bench``: latency of each RL² component vs batch size (the paper's latency table), CPU and CUDA.

For one observation and B candidates: the **base VLA** (one shared prefix, B action chunks with every denoising
step), the **steering head** (B action blocks from its flow), the **verifier** (critic scores of B candidates)
and the **detector** (one LSTM step on B latents). Median of ``--repeats`` after a warm-up, in ms::

    rl2-bench --base=tiny --batch_sizes='[1,2,4,8,16,32,64,128]'
    rl2-bench --base=pi0_proportioned --batch_sizes='[1,8,32]' --device=cuda --output=outputs/bench.md

``--base=pi0_proportioned`` is pi0's real widths with ``--depth`` layers (random weights): the per-layer costs of pi0
without its 3 B parameters; ``--base=full_size`` is pi0 at its real sizes (random weights,
:func:`~lerobot_rl2.bases.tiny.full_size_spec`). The steering head, verifier and detector are at the paper's sizes
either way.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import draccus
import torch
from tqdm import tqdm


@dataclass
class BenchConfig:
    base: str = "tiny"  # tiny | pi0_proportioned | full_size (pi0's real sizes, random weights)
    depth: int = 2  # layers of the pi0-proportioned base
    batch_sizes: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16, 32, 64, 128])
    repeats: int = 5
    device: str = "auto"  # auto: cuda when present, else cpu
    base_dtype: str = "auto"  # the base's precision (--policy.base_dtype): auto / float32 / bfloat16
    output: str | None = None  # markdown file (also printed)


def _time(fn, repeats: int, device: str) -> float:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        out.append((time.perf_counter() - t) * 1000)
    return statistics.median(out)


_COMPONENTS = ["base VLA (B chunks, shared prefix)", "steering head (B blocks)", "verifier: critic (B scores)",
               "detector: LSTM step (B latents)"]  # fmt: skip


def _make_base(cfg: BenchConfig, work: Path) -> tuple[Path, int]:
    """The base ``cfg.base`` names, written under ``work``, and its image size; SystemExit for an unknown one."""
    from lerobot_rl2.bases.tiny import default_features, full_size_spec, make_tiny_base, pi0_proportioned_spec

    if cfg.base == "full_size":
        inputs, outputs = default_features(7, 7, ("front",), (224, 224))
        base = make_tiny_base("pi0", work / "base", spec=full_size_spec("pi0"), input_features=inputs,
                              output_features=outputs, chunk_size=50, num_steps=10, max_state_dim=32,
                              max_action_dim=32)  # fmt: skip
        return base, 224
    if cfg.base == "pi0_proportioned":
        inputs, outputs = default_features(7, 7, ("front",), (224, 224))
        base = make_tiny_base("pi0", work / "base", spec=pi0_proportioned_spec("pi0", cfg.depth), input_features=inputs,
                              output_features=outputs, chunk_size=50, num_steps=10)  # fmt: skip
        return base, 224
    if cfg.base == "tiny":
        return make_tiny_base("pi0", work / "base", seed=0), 32
    raise SystemExit(f"--base must be tiny, pi0_proportioned or full_size, got {cfg.base!r}")


def _time_batch(policy: Any, critic: Any, batch: dict, b: int, det_dim: int, repeats: int, device: str) -> list[float]:
    """Median latency (ms) of each of :data:`_COMPONENTS`, in that order, at batch size ``b``."""
    from lerobot_rl2.heads.verifiers import VerifierInput

    sampler, head, det = policy._extractor.sampler, policy.steering, policy.detector
    adapter = sampler.adapter

    def base_fn() -> None:
        ctx = adapter.expand(sampler.encode(batch, [[batch["task"][0]]]), b)
        adapter.sample(ctx, noise=torch.randn(b, adapter.chunk_size, adapter.max_action_dim, device=device),
                       return_latents=False)  # fmt: skip

    e = torch.randn(b, head.obs_dim, device=device)
    x = torch.randn(1, 1, b, adapter.chunk_size, adapter.action_dim, device=device)
    inp = VerifierInput(observation=batch, prompts=[["p"]], actions=x, actions_norm=x, latents=e[:1, None])
    ed = torch.randn(b, det_dim, device=device)

    def det_fn() -> None:
        det.reset()
        det.step(ed)

    return [_time(base_fn, repeats, device), _time(lambda: head.sample(e), repeats, device),
            _time(lambda: critic.score(inp), repeats, device), _time(det_fn, repeats, device)]  # fmt: skip


def _table(cfg: BenchConfig, policy: Any, device: str, rows: dict[str, list[float]]) -> str:
    """The markdown report of ``rows`` (component -> ms per batch size)."""
    adapter, st = policy._extractor.sampler.adapter, policy.config.steering
    n_base = sum(p.numel() for p in policy.base.parameters())
    name = torch.cuda.get_device_name() if device.startswith("cuda") else f"CPU ({os.cpu_count()} cores visible)"
    lines = [f"# rl2-bench — latency (ms, median of {cfg.repeats}) vs batch size B", "",
             f"Device: {name}. Base: {cfg.base} ({n_base / 1e6:.1f} M parameters, {cfg.base_dtype} precision, "
             f"{adapter.num_steps} denoising steps, "
             f"chunk {adapter.chunk_size}); heads at the paper's sizes (latent {policy.steering.obs_dim}, "
             f"{st.num_critics} critics of {st.num_layers}x{st.hidden_dim}, {st.flow_steps} flow steps).", "",
             "| component | " + " | ".join(f"B={b}" for b in cfg.batch_sizes) + " |",
             "|---|" + "---:|" * len(cfg.batch_sizes)]  # fmt: skip
    for k, v in rows.items():
        lines.append(f"| {k} | " + " | ".join(f"{t:.1f}" for t in v) + " |")
    return "\n".join(lines) + "\n"


def run(cfg: BenchConfig) -> str:
    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
    from lerobot_rl2.heads.verifiers import CriticVerifier

    device = cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    base, size = _make_base(cfg, Path(tempfile.mkdtemp()))
    rcfg = RL2Config(base_policy_path=str(base), push_to_hub=False, device=device,
                     base_dtype=cfg.base_dtype)  # paper-sized heads (defaults)  # fmt: skip
    policy = RL2Policy(rcfg).eval().to(device)
    pre, _ = make_rl2_pre_post_processors(policy.config)
    cams = [k for k in policy.config.input_features if k.startswith("observation.images.")]
    obs = {k: torch.rand(1, 3, size, size) for k in cams}
    obs.update({"observation.state": torch.randn(1, 7), "task": ["put the red cube in the toolbox"]})
    batch = pre(obs)
    critic = CriticVerifier(policy.steering, rcfg.steering.horizon, rcfg.steering.action_dims)
    det_dim = policy._extractor.feature_dim(rcfg.detector_latent)
    rows: dict[str, list[float]] = {k: [] for k in _COMPONENTS}
    with torch.inference_mode():
        for b in tqdm(cfg.batch_sizes, desc="rl2-bench", unit="batch size"):
            for k, t in zip(_COMPONENTS, _time_batch(policy, critic, batch, b, det_dim, cfg.repeats, device),
                            strict=True):  # fmt: skip
                rows[k].append(t)
    text = _table(cfg, policy, device, rows)
    if cfg.output:
        Path(cfg.output).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.output).write_text(text)
    print(text)
    return text


def main() -> None:
    run(draccus.parse(BenchConfig))


if __name__ == "__main__":
    main()

"""Benchmark: RL² around full-size pi0 / pi0.5 on this machine (random weights, the real architectures).

For each ``--kinds`` base (:func:`lerobot_rl2.bases.tiny.full_size_spec`: Gemma-2B + SigLIP so400m + the Gemma-300M
expert, 2 cameras at 224 px, chunk 50, 10 denoising steps), wrapped in rl2 with paper-size heads:

1. load the rl2 policy (the base from disk, as ``--policy.path`` does);
2. extract latents for ``--frames`` frames (what ``rl2-extract-latents`` runs per frame);
3. ``--train_steps`` steering-head updates at batch ``--train_batch`` (the update ``lerobot-train`` runs);
4. one replanning step at N = P x S candidates per mode, timed by component (prefix encoding, the probes, the
   candidates' flow, steering-head velocity inside it, verifier, detector).

``openvla`` is sized, not built: OpenVLA-7B's parameters counted on the meta device, its weights against this
machine's memory, and a prefill's time estimated from this CPU's measured matmul rates (:func:`openvla_geometry`).

Memory: the process's peak RSS per phase (``VmHWM``, reset before each), the weights, the prefix KV cache per prompt
and after the expansion to S candidates. Writes a markdown report; measure on idle cores::

    .venv/bin/python scripts/bench_full_size.py --kinds pi0 pi05 --output docs/results/full_size_cpu.md
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import shutil
import statistics
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
from tqdm import tqdm

TASK = "put the red cube in the toolbox"
MODES = ("vanilla", "rephrase", "compose_always", "compose_adaptive")
GIB = 2**30


def peak_rss_reset() -> None:
    """Reset the kernel's peak-RSS counter of this process (``VmHWM``)."""
    with contextlib.suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")


def peak_rss_gib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024 / GIB
    return float("nan")


def cache_bytes(pkv: Any) -> int:
    """Bytes held by a transformers cache's keys and values."""
    return sum(t.numel() * t.element_size() for layer in pkv for t in layer[:2] if isinstance(t, torch.Tensor))


class Timers:
    """Wall time per named call (methods wrapped on their instances for the duration of a block)."""

    def __init__(self) -> None:
        self.calls: dict[str, list[float]] = defaultdict(list)
        self.notes: dict[str, Any] = {}

    @contextlib.contextmanager
    def wrap(self, obj: Any, method: str, name: str, after: Any = None):
        orig = getattr(obj, method)

        def timed(*args: Any, **kwargs: Any) -> Any:
            t = time.perf_counter()
            out = orig(*args, **kwargs)
            self.calls[name].append(time.perf_counter() - t)
            if after is not None:
                after(args, out)
            return out

        setattr(obj, method, timed)
        try:
            yield
        finally:
            delattr(obj, method)  # the class's method again


def build_base(kind: str, work: Path, depth: int | None) -> Path:
    """The full-size base (``depth``: pi0's widths with that many layers instead) written to disk; the built model is
    freed on return."""
    from lerobot_rl2.bases.tiny import default_features, full_size_spec, make_tiny_base, pi0_proportioned_spec

    inputs, outputs = default_features(7, 7, ("front", "wrist"), (224, 224))
    spec = full_size_spec(kind) if depth is None else pi0_proportioned_spec(kind, depth)
    return make_tiny_base(kind, work / kind, spec=spec, input_features=inputs, output_features=outputs,
                          chunk_size=50, num_steps=10, max_state_dim=32, max_action_dim=32,
                          tokenizer_max_length=48 if kind == "pi0" else 200)  # fmt: skip


@contextlib.contextmanager
def phase(report: dict, name: str) -> Iterator[None]:
    """Times the block and records its peak RSS under ``report[name]`` (``s``, ``peak_rss_gib``)."""
    gc.collect()
    peak_rss_reset()
    t = time.perf_counter()
    yield
    report[name] = {"s": time.perf_counter() - t, "peak_rss_gib": peak_rss_gib()}


def observation(pre: Any, frames: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    raw = {f"observation.images.{c}": torch.rand(frames, 3, 224, 224, generator=g) for c in ("front", "wrist")}
    raw.update({"observation.state": torch.randn(frames, 7, generator=g), "task": [TASK] * frames})
    return pre(raw)


def train_steps(policy: Any, steps: int, batch: int) -> list[float]:
    """Steering-head updates on stored-latent batches (loss, backward, the preset optimizer, EMA)."""
    from lerobot_rl2.heads.networks import SteeringBatch

    head, sc = policy.steering, policy.config.steering
    opt = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    g = torch.Generator().manual_seed(0)
    times = []
    for _ in range(steps):
        obs, next_obs = torch.randn(2, batch, head.obs_dim, generator=g)
        actions = torch.randn(batch, sc.horizon * sc.action_dims, generator=g).clamp(-1, 1)
        sb = SteeringBatch(obs=obs, actions=actions, chunk_reward=torch.rand(batch, generator=g), next_obs=next_obs,
                           next_mask=torch.ones(batch))  # fmt: skip
        t = time.perf_counter()
        loss, _ = head.compute_losses(sb)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
        times.append(time.perf_counter() - t)
    return times


def replan(policy: Any, pre: Any, mode: str) -> dict:
    """One replanning step of ``mode``: seconds per component, cache sizes, peak RSS."""
    policy.config.mode = mode
    policy.reset()
    sampler = policy._extractor.sampler
    adapter, planner = sampler.adapter, policy._planner
    timers = Timers()
    batch = observation(pre, 1)

    def on_encode(args: Any, ctx: Any) -> None:
        timers.notes["prefix_rows"] = ctx.rows
        timers.notes["cache_per_prompt_mib"] = cache_bytes(ctx.past_key_values) / ctx.rows / 2**20

    def on_expand(args: Any, ctx: Any) -> None:
        timers.notes["cache_expanded_mib"] = cache_bytes(ctx.past_key_values) / 2**20

    with contextlib.ExitStack() as stack:
        stack.enter_context(timers.wrap(sampler, "encode", "prefix (tokenize, SigLIP, VLM)", on_encode))
        stack.enter_context(timers.wrap(adapter, "expand", "expand to candidates", on_expand))
        stack.enter_context(timers.wrap(adapter, "sample", "flow sampling"))
        stack.enter_context(timers.wrap(policy.steering, "velocity", "steering head velocity (inside the flow)"))
        stack.enter_context(timers.wrap(planner.verifier, "score", "verifier"))
        stack.enter_context(timers.wrap(policy.detector, "step", "detector"))
        torch.manual_seed(0)
        step: dict[str, dict] = {}
        with phase(step, "step"), torch.inference_mode():
            policy.predict_action_chunk(batch)
    out = {"total_s": step["step"]["s"], "peak_rss_gib": step["step"]["peak_rss_gib"], **timers.notes}
    flow = timers.calls.pop("flow sampling", [])
    out["components_s"] = {k: sum(v) for k, v in timers.calls.items()}
    out["components_s"].update({"flow: probes": sum(flow[:1]), "flow: candidates": sum(flow[1:])})
    return out


def bench_kind(kind: str, work: Path, args: argparse.Namespace) -> dict:
    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
    from lerobot_rl2.heads.calibration import RL2State, make_calibration

    report: dict[str, Any] = {}
    with phase(report, "build"):
        base = build_base(kind, work, args.depth)
    reph = work / "rephrases.json"
    reph.write_text(json.dumps({TASK: [f"{TASK}, variant {i}" for i in range(args.prompts)]}))
    flagged = RL2State(detector=make_calibration({"*": {0.1: np.full(100, -np.inf)}}, 1))  # every step composed
    with phase(report, "load rl2 (base from disk)"):
        cfg = RL2Config(
            base_policy_path=str(base), mode="compose_adaptive", rephrases_path=str(reph), push_to_hub=False
        )
        cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = args.prompts, args.samples
        policy = RL2Policy(cfg, rl2_state=flagged).eval()
    report["weights_gib"] = {"base": sum(p.numel() * p.element_size() for p in policy.base.parameters()) / GIB,
                             "heads": sum(p.numel() * p.element_size() for p in policy.parameters()) / GIB}  # fmt: skip
    report["base_params_b"] = sum(p.numel() for p in policy.base.parameters()) / 1e9
    pre, _ = make_rl2_pre_post_processors(policy.config)
    with phase(report, f"extract latents ({args.frames} frames)"), torch.inference_mode():
        policy._extractor(observation(pre, args.frames, seed=1), list(range(args.frames)))
    with phase(report, f"head training ({args.train_steps} updates, batch {args.train_batch})"):
        report["train_step_s"] = statistics.median(train_steps(policy, args.train_steps, args.train_batch))
    report["modes"] = {}
    for mode in tqdm(args.modes, desc=f"{kind}: replanning steps", unit="mode"):
        report["modes"][mode] = replan(policy, pre, mode)
    del policy
    gc.collect()
    shutil.rmtree(base, ignore_errors=True)
    return report


def matmul_gflops(dtype: torch.dtype, tokens: int = 276, width: int = 4096, hidden: int = 11008) -> float:
    """This CPU's rate on a Llama-2-7B MLP matmul (``tokens`` rows) in ``dtype``, GFLOP/s (median of 3)."""
    a, w = torch.randn(tokens, width, dtype=dtype), torch.randn(hidden, width, dtype=dtype)
    a @ w.T
    times = []
    for _ in range(3):
        t = time.perf_counter()
        a @ w.T
        times.append(time.perf_counter() - t)
    return 2 * tokens * width * hidden / statistics.median(times) / 1e9


def openvla_geometry() -> dict:
    """OpenVLA-7B's size (Prismatic: DINOv2 ViT-L/14 + SigLIP so400m at 224 px, a fused-GELU MLP projector,
    Llama-2-7B with a 32,064-token vocabulary), counted on the meta device, and what a replanning step would cost here:
    its weights in bf16 / fp32 against this machine's memory, and one prompt's prefill (256 image + 20 text tokens) at
    the measured matmul rates. An estimate: the model is not built (nothing is run through it)."""
    from transformers import (
        Dinov2Config,
        Dinov2Model,
        LlamaConfig,
        LlamaForCausalLM,
        SiglipVisionConfig,
        SiglipVisionModel,
    )

    with torch.device("meta"):
        llm = LlamaForCausalLM(LlamaConfig(hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                                           num_attention_heads=32, vocab_size=32064))  # fmt: skip
        dino = Dinov2Model(Dinov2Config(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16,
                                        intermediate_size=4096, patch_size=14, image_size=224))  # fmt: skip
        siglip_cfg = SiglipVisionConfig(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27,
                                        num_attention_heads=16, patch_size=14, image_size=224)  # fmt: skip
        siglip = SiglipVisionModel(siglip_cfg)
    fused = 1024 + 1152
    projector = fused * 4 * fused + 4 * fused * 4096 + 4096 * 4096  # fc1, fc2, fc3 (weights; biases are negligible)
    counts = {name: sum(p.numel() for p in m.parameters()) for name, m in
              (("llama-2-7b", llm), ("dinov2-vit-l", dino), ("siglip-so400m", siglip))}  # fmt: skip
    counts["projector"] = projector
    total = sum(counts.values())
    tokens = 256 + 20
    flops = 2 * counts["llama-2-7b"] * tokens + 2 * (counts["dinov2-vit-l"] + counts["siglip-so400m"]) * 256
    rates = {"bfloat16": matmul_gflops(torch.bfloat16), "float32": matmul_gflops(torch.float32)}
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / GIB
    return {"params_b": {k: v / 1e9 for k, v in counts.items()}, "total_params_b": total / 1e9,
            "weights_gib": {"bfloat16": 2 * total / GIB, "float32": 4 * total / GIB}, "machine_memory_gib": mem,
            "matmul_gflops": rates, "prefill_tflop": flops / 1e12,
            "prefill_s_estimate": {k: flops / (r * 1e9) for k, r in rates.items()}}  # fmt: skip


def markdown(reports: dict[str, dict], args: argparse.Namespace) -> str:
    lines = [f"# Full-size pi0 / pi0.5 wrapped in rl2, CPU ({os.cpu_count()} cores visible, fp32, random weights)", "",
             f"2 cameras at 224 px, chunk 50, 10 denoising steps; N = {args.prompts} prompts x {args.samples} samples "
             "per replanning step (vanilla: 1); paper-size heads.", ""]  # fmt: skip
    for kind, r in reports.items():
        if kind == "openvla":
            lines += openvla_markdown(r, args)
            continue
        w = r["weights_gib"]
        head = (
            f"## {kind}: {r['base_params_b']:.2f} B parameters ({w['base']:.1f} GiB fp32; heads {w['heads']:.2f} GiB)"
        )
        lines += [head, "", "| phase | time (s) | peak RSS (GiB) |", "|---|---:|---:|"]
        for name, p in r.items():
            if isinstance(p, dict) and "peak_rss_gib" in p and name != "modes":
                lines.append(f"| {name} | {p['s']:.1f} | {p['peak_rss_gib']:.1f} |")
        lines += ["", f"Steering-head update: {r['train_step_s']:.2f} s (median).", "",
                  "| mode | total (s) | " + " | ".join(_COMPONENTS) + " | peak RSS (GiB) | KV cache per prompt (MiB) | "
                  "KV cache after expansion (MiB) |", "|---|" + "---:|" * (len(_COMPONENTS) + 4)]  # fmt: skip
        for mode, m in r["modes"].items():
            comp = " | ".join(f"{m['components_s'].get(c, 0.0):.1f}" for c in _COMPONENTS)
            cache = f"{m.get('cache_per_prompt_mib', 0):.1f} | {m.get('cache_expanded_mib', 0):.1f}"
            lines.append(f"| {mode} | {m['total_s']:.1f} | {comp} | {m['peak_rss_gib']:.1f} | {cache} |")
        lines.append("")
    return "\n".join(lines)


def openvla_markdown(r: dict, args: argparse.Namespace) -> list[str]:
    w, t = r["weights_gib"], r["prefill_s_estimate"]
    parts = ", ".join(f"{k} {v:.2f} B" for k, v in r["params_b"].items())
    n_prompts = args.prompts
    return [
        f"## openvla: OpenVLA-7B's geometry, {r['total_params_b']:.2f} B parameters ({parts}); not built",
        "",
        f"- weights: {w['bfloat16']:.1f} GiB in bf16, {w['float32']:.1f} GiB in fp32; this machine has "
        f"{r['machine_memory_gib']:.1f} GiB: "
        + ("bf16 fits, fp32 does not;" if w["float32"] > r["machine_memory_gib"] > w["bfloat16"] else "see the sizes;"),
        f"- this CPU's matmul rate at Llama-2-7B's MLP shape: {r['matmul_gflops']['bfloat16']:.1f} GFLOP/s in bf16, "
        f"{r['matmul_gflops']['float32']:.1f} in fp32;",
        f"- one prompt's prefill (256 image + 20 text tokens, {r['prefill_tflop']:.2f} TFLOP) would take about "
        f"{t['bfloat16'] / 60:.0f} min in bf16, so a replanning step with {n_prompts} prompts about "
        f"{n_prompts * t['bfloat16'] / 60:.0f} min before any action token: an estimate from the rates, not run.",
        "",
    ]


_COMPONENTS = ("prefix (tokenize, SigLIP, VLM)", "flow: probes", "flow: candidates",
               "steering head velocity (inside the flow)", "expand to candidates", "verifier", "detector")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", nargs="+", default=["pi0", "pi05", "openvla"], help="pi0 | pi05 | openvla (sized only)")
    ap.add_argument("--prompts", type=int, default=8)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--depth", type=int, default=None, help="a smoke run: pi0's widths with this many layers")
    ap.add_argument("--train_steps", type=int, default=3)
    ap.add_argument("--train_batch", type=int, default=256)
    ap.add_argument("--output", type=Path, default=None, help="markdown report (also printed); a .json beside it")
    ap.add_argument("--from_json", type=Path, default=None, help="render the report of a saved .json, run nothing")
    args = ap.parse_args()
    if args.from_json:
        print(markdown(json.loads(args.from_json.read_text()), args))
        return
    work = Path(tempfile.mkdtemp(prefix="bench_full_size_"))
    reports = {}
    for kind in args.kinds:
        reports[kind] = openvla_geometry() if kind == "openvla" else bench_kind(kind, work, args)
        if args.output:  # after each base: a crash in the next one keeps this one's figures
            args.output.with_suffix(".json").write_text(json.dumps(reports, indent=1))
    text = markdown(reports, args)
    print(text)
    if args.output:
        args.output.write_text(text)


if __name__ == "__main__":
    main()

"""The project's GPU check: one command, one markdown report (``<output>/gpu_check.md``). See ``docs/benchmarks.md``.

    bash scripts/gpu_check.sh [--output outputs/gpu_check] [--smoke]

On a CUDA machine (≤ 8 minutes on one GPU):

1. **CUDA path**: every mode on the pi0, pi0.5 and SmolVLA tiny bases, fp32 and bf16 bases, on the GPU (a finite
   chunk each), the GPU's ``vanilla`` chunk against the CPU's on the same noise, and QAM training steps on the GPU
   (finite losses, the weights moved);
2. **latency** (``rl2-bench``) at N = 1 / 8 / 40 candidates: the pi0-proportioned base (2 layers) and full-size pi0
   (``rl2-bench --base=full_size``: Gemma-2B, SigLIP so400m and the Gemma-300M expert at their real sizes, random
   weights), each in fp32 and bf16, beside the paper's table (RTX 5090);
3. **QAM training updates/s** at the paper's sizes (``scripts/bench_qam.py``).

Without a GPU, or with ``--smoke``, it runs the same steps on the CPU at smoke sizes (the tiny base, small heads): the
CPU fallback CI runs, which checks that the script and its report work, not any GPU figure.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch

REPO = Path(__file__).resolve().parents[1]
PAPER_MS = {1: 232, 8: 320, 32: 724, 64: 1541}  # rl2_paper.tex, "Scaling time analysis": pi0 alone, RTX 5090
TASK = "pick up the red cube and put it in the toolbox"


def _check(rows: list[tuple[str, str, str]], name: str, fn) -> None:
    """Run one check, recording pass / FAIL and a detail (the error's last line when it fails)."""
    t = time.perf_counter()
    try:
        detail = fn() or ""
        rows.append((name, "pass", f"{detail} ({time.perf_counter() - t:.1f} s)".strip()))
    except Exception as e:  # a check that fails is reported, and the others still run
        last = traceback.format_exception_only(type(e), e)[-1].strip()
        rows.append((name, "FAIL", last[:300]))


def _modes_on(device: str, kind: str, dtype: str, work: Path) -> str:
    sys.path.insert(0, str(REPO / "tests"))
    import numpy as np
    from conftest import make_batch, placeholder_state

    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
    from lerobot_rl2.bases.tiny import make_tiny_base
    from lerobot_rl2.configuration_rl2 import MODES

    base = work / kind
    if not base.is_dir():
        make_tiny_base(kind, base, seed=1)
    reph = work / "rephrases.json"
    reph.write_text(json.dumps({TASK: ["move the red cube to the toolbox", "put the red cube inside the tool box"]}))
    for mode in MODES:
        cfg = RL2Config(base_policy_path=str(base), base_dtype=dtype, mode=mode, rephrases_path=str(reph),
                        device=device, push_to_hub=False)  # fmt: skip
        cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
        cfg.sampling.num_prompts, cfg.sampling.samples_per_prompt = 2, 2
        policy = RL2Policy(cfg, rl2_state=placeholder_state() if mode == "compose_adaptive" else None).to(device)
        if mode == "compose_adaptive":
            policy.set_detector_band(np.full(5, 0.5))
        pre, post = make_rl2_pre_post_processors(policy.config)
        policy.reset()
        torch.manual_seed(0)
        with torch.inference_mode():
            chunk = post(policy.predict_action_chunk(pre(make_batch(2, task=TASK))))
        if not torch.isfinite(chunk).all():
            raise AssertionError(f"{mode}: a non-finite chunk")
    return f"{len(MODES)} modes"


def _gpu_matches_cpu(device: str, work: Path) -> str:
    """The vanilla chunk on ``device`` against the CPU's, from the same initial noise."""
    sys.path.insert(0, str(REPO / "tests"))
    from conftest import make_batch

    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors

    out = {}
    for dev in ("cpu", device):
        policy = RL2Policy(RL2Config(base_policy_path=str(work / "pi0"), device=dev, push_to_hub=False)).to(dev)
        pre, _ = make_rl2_pre_post_processors(policy.config)
        adapter = policy._extractor.sampler.adapter
        noise = torch.randn(2, adapter.chunk_size, adapter.max_action_dim, generator=torch.Generator().manual_seed(0))
        with torch.inference_mode():
            ctx = policy._extractor.sampler.encode(pre(make_batch(2, task=TASK)), [[TASK], [TASK]])
            out[dev] = adapter.sample(ctx, noise=noise.to(dev), return_latents=False).actions.float().cpu()
    err = (out[device] - out["cpu"]).abs().max().item()
    if not err < 1e-3:
        raise AssertionError(f"largest {device} - cpu difference {err:.2e}")
    return f"largest {device} − cpu difference {err:.1e}"


def _qam_steps(device: str, smoke: bool) -> str:
    from lerobot_rl2.configuration_rl2 import NetworkClippedAdamConfig, SteeringConfig
    from lerobot_rl2.heads.networks import SteeringBatch, network_param_groups
    from lerobot_rl2.heads.qam import SteeringHead

    torch.manual_seed(0)
    cfg = SteeringConfig(hidden_dim=32 if smoke else 512, num_critics=2 if smoke else 10)
    d_obs, b = (16, 8) if smoke else (1024, 256)
    head = SteeringHead(cfg, obs_dim=d_obs).to(device)
    opt = NetworkClippedAdamConfig(lr=cfg.lr).build(network_param_groups(head))
    before = [p.detach().clone() for p in head.actor.parameters()]
    for _ in range(5):
        sb = SteeringBatch(torch.randn(b, d_obs, device=device), torch.rand(b, head.act_dim, device=device) * 2 - 1,
                           -torch.rand(b, device=device), torch.randn(b, d_obs, device=device),
                           torch.ones(b, device=device))  # fmt: skip
        loss, _ = head.compute_losses(sb)
        opt.zero_grad()
        loss.backward()
        opt.step()
        head.update_targets()
        if not math.isfinite(loss.item()):
            raise AssertionError(f"a non-finite QAM loss: {loss.item()}")
    if all(torch.equal(a, p) for a, p in zip(before, head.actor.parameters(), strict=True)):
        raise AssertionError("the actor did not move")
    return f"5 updates, last loss {loss.item():.3f}"


def _latency(device: str, smoke: bool) -> list[str]:
    from lerobot_rl2.scripts.bench import BenchConfig, run

    sizes = [1, 8, 40]
    runs = [("tiny", 2, "auto")] if smoke else [
        (base, 2, dtype) for base in ("pi0_proportioned", "full_size")
        for dtype in ("float32", "bfloat16")]  # fmt: skip
    out = []
    for base, depth, dtype in runs:
        label = "full-size pi0" if base == "full_size" else base
        try:
            text = run(BenchConfig(base=base, depth=depth, batch_sizes=sizes, repeats=1 if smoke else 3, device=device,
                                   base_dtype=dtype))  # fmt: skip
            out += [f"### {label}, {dtype}", "", *text.splitlines()[2:], ""]
        except Exception as e:  # e.g. out of memory at full size: say so, go on
            out += [f"### {label}, {dtype}", "", f"not measured: {type(e).__name__}: {str(e)[:300]}", ""]
    out += ["The paper's pi0 alone (RTX 5090, ms): " + ", ".join(f"B={b}: {t}" for b, t in PAPER_MS.items()), ""]
    return out


def _qam_rate(device: str, smoke: bool) -> str:
    args = ["--steps=2", "--warmup=1", "--batch=8", "--latent=16", "--width=32", "--critics=2"] if smoke else [
        "--steps=20", "--warmup=3"]  # fmt: skip
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "bench_qam.py"), "--json", f"--device={device}", *args],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    if r.returncode:
        return f"not measured: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}"
    got = json.loads(r.stdout.strip().splitlines()[-1])
    return f"{got['updates_per_s']:.2f} updates/s ({'smoke sizes' if smoke else 'batch 256, the paper sizes'})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--output", default="outputs/gpu_check")
    ap.add_argument("--smoke", action="store_true", help="smoke sizes (the CPU fallback's, run in CI)")
    args = ap.parse_args()
    cuda = torch.cuda.is_available()
    device, smoke = ("cuda", args.smoke) if cuda else ("cpu", True)
    name = torch.cuda.get_device_name() if cuda else f"CPU ({os.cpu_count()} cores): no GPU, the CPU fallback"
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rl2_gpu_check_") as work:  # the checkpoints the checks write
        rows = _run_checks(device, smoke, Path(work))
    report = _report(rows, device, name, smoke, t0)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_check.md").write_text("\n".join(report) + "\n")
    print("\n".join(report))
    failed = [n for n, r, _ in rows if r != "pass"]
    if failed:
        raise SystemExit(f"gpu check: {len(failed)} check(s) failed: {failed}; see {out / 'gpu_check.md'}")


def _run_checks(device: str, smoke: bool, work: Path) -> list[tuple[str, str, str]]:
    """The CUDA path's checks, each a row (check, pass / FAIL, detail); their checkpoints go to ``work``."""
    rows: list[tuple[str, str, str]] = []
    # smoke: pi0 only (tests/integration/test_bf16.py runs every mode of every tiny base in both precisions)
    for kind in ("pi0",) if smoke else ("pi0", "pi05", "smolvla"):
        for dtype in ("float32", "bfloat16"):
            _check(
                rows,
                f"every mode, {kind}, {dtype} base, {device}",
                lambda k=kind, d=dtype: _modes_on(device, k, d, work),
            )
    _check(rows, f"vanilla chunk on {device} vs cpu, same noise", lambda: _gpu_matches_cpu(device, work))
    _check(rows, f"QAM training steps on {device}", lambda: _qam_steps(device, smoke))
    return rows


def _report(rows: list[tuple[str, str, str]], device: str, name: str, smoke: bool, t0: float) -> list[str]:
    """The report's lines: the header, the checks' table, then the latency and QAM figures it measures now; the
    total time counts from ``t0`` (the checks' start)."""
    cuda = device == "cuda"
    return ["# rl2 GPU check", "", f"Device: {name}. torch {torch.__version__}"
              + (f", CUDA {torch.version.cuda}" if cuda else "") + f". Sizes: {'smoke' if smoke else 'full'}.", "",
              "## CUDA path" if cuda else "## Checks (CPU fallback)", "",
              "| check | result | detail |", "|---|---|---|",
              *[f"| {n} | {r} | {d} |" for n, r, d in rows], "", "## Latency (rl2-bench, ms)", "",
              *_latency(device, smoke), "## QAM training", "", _qam_rate(device, smoke), "",
              f"Total: {time.perf_counter() - t0:.0f} s."]  # fmt: skip


if __name__ == "__main__":
    main()

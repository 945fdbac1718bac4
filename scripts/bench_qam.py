"""Benchmark: QAM training updates/s at the paper's sizes, on this machine, alone or side by side with the
reference JAX QAM (``scripts/bench_qam_reference.py``).

Batch 256, width 512 (4 layers), K = 10 critics, latent 1024, H·A = 28 (pi0: 4 steps x 7 dims), 10 flow steps.
One update = critic TD + BC flow + adjoint matching losses, backward, the per-network clip and Adam of
``--policy.type=rl2``'s optimizer preset, EMA target updates.

    .venv/bin/python scripts/bench_qam.py --steps 10
    # ours against the reference, interleaved (ABAB) in fresh processes; --threads 1 pins both to one core
    .venv/bin/python scripts/bench_qam.py --steps 10 --rounds 3 --reference_python ../qam_venv/bin/python \\
        --qam_repo ../qam [--threads 1]

``--plain`` runs the plain update, without the fast path (every flow step's full first layer, torch's tanh-GELU
kernel, per-tensor EMA, Adam and clipping, glibc's default allocator thresholds), to measure what the fast path buys
in the same run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from lerobot_rl2.configuration_rl2 import SteeringConfig
from lerobot_rl2.heads.host_memory import keep_freed_memory
from lerobot_rl2.heads.networks import EnsembleMLP, SteeringBatch, VelocityField, network_param_groups
from lerobot_rl2.heads.qam import SteeringHead


def _plain_update_path() -> None:
    """The plain update, for ``--plain``: the plain forward at every flow step and for the terminal adjoint's
    critic, torch's tanh-GELU kernel, a per-tensor EMA, Adam / clipping one tensor at a time, and glibc's default
    allocator thresholds (the rollout's f_θ velocities are reused by the loss in both)."""
    import lerobot_rl2.configuration_rl2 as conf
    import lerobot_rl2.heads.networks as networks

    VelocityField.conditioned = lambda self, obs, repeats=1: lambda x, s: self(obs.repeat(repeats, 1), x, s)
    EnsembleMLP.conditioned = lambda self, obs: lambda a: self(torch.cat([obs, a], dim=-1))
    networks.gelu_tanh = lambda x: torch.nn.functional.gelu(x, approximate="tanh")

    @torch.no_grad()
    def update_targets(self) -> None:
        for online, target in ((self.critic, self.target_critic), (self.prior, self.target_prior)):
            for p, tp in zip(online.parameters(), target.parameters(), strict=True):
                tp.lerp_(p, self.cfg.target_tau)

    SteeringHead.update_targets = update_targets

    def clip_each_group(optimizer: torch.optim.Optimizer, max_norm: float) -> None:
        for group in optimizer.param_groups:
            torch.nn.utils.clip_grad_norm_(group["params"], max_norm, foreach=False)

    conf.clip_each_group = clip_each_group
    conf.ADAM_OPTIONS = {"foreach": False}


def measure(args: argparse.Namespace) -> dict:
    from lerobot_rl2.configuration_rl2 import NetworkClippedAdamConfig

    if args.plain:
        _plain_update_path()
    elif args.device == "cpu":
        keep_freed_memory()  # as RL2Policy.forward does before an update on CPU
    torch.manual_seed(0)
    cfg = SteeringConfig(hidden_dim=args.width, num_critics=args.critics)
    head = SteeringHead(cfg, obs_dim=args.latent).to(args.device)
    opt = NetworkClippedAdamConfig(lr=cfg.lr, network_clip_norm=cfg.grad_clip_norm).build(network_param_groups(head))
    b, d, dev = args.batch, cfg.horizon * cfg.action_dims, args.device

    def batch() -> SteeringBatch:
        return SteeringBatch(torch.randn(b, args.latent, device=dev), torch.rand(b, d, device=dev) * 2 - 1,
                             -torch.rand(b, device=dev), torch.randn(b, args.latent, device=dev),
                             torch.ones(b, device=dev))  # fmt: skip

    def step(sb: SteeringBatch) -> None:
        loss, _ = head.compute_losses(sb)
        opt.zero_grad()
        loss.backward()
        opt.step()
        head.update_targets()

    for _ in range(args.warmup):
        step(batch())
    data = [batch() for _ in range(args.steps)]
    if dev.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    with torch.profiler.profile() if args.profile else contextlib.nullcontext() as prof:
        for sb in data:
            step(sb)
    if dev.startswith("cuda"):
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t) / args.steps
    if prof is not None:
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20, max_name_column_width=40))
        with torch.profiler.profile(with_flops=True) as counted:  # counting slows the ops: one more update, untimed
            step(data[0])
        print(_matmul_rates(prof.key_averages(), counted.key_averages(), args.steps, dev))
    n_params = sum(p.numel() for p in head.parameters() if p.requires_grad)
    return {"impl": "ours (torch, plain)" if args.plain else "ours (torch)", "updates_per_s": 1 / dt,
            "torch": torch.__version__, "threads": torch.get_num_threads(), "params_m": n_params / 1e6}  # fmt: skip


def _matmul_rates(timed, counted, steps: int, device: str) -> str:
    """The matmuls' FLOPs per update (``counted``: one update profiled with FLOP counting) and their rate in the
    ``timed`` profile of ``steps`` updates, beside a 2048² fp32 matmul's rate on this device at the same threads."""
    names = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}
    flops = sum(e.flops for e in counted if e.key in names)
    seconds = sum(e.self_device_time_total if device != "cpu" else e.self_cpu_time_total
                  for e in timed if e.key in names) / 1e6 / steps  # fmt: skip
    a = torch.randn(2048, 2048, device=device)
    for _ in range(3):
        a @ a
    if device.startswith("cuda"):
        torch.cuda.synchronize()  # the warm-up's kernels finish before the clock starts
    t, n = time.perf_counter(), 10
    for _ in range(n):
        a @ a
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    peak = 2 * 2048**3 * n / (time.perf_counter() - t)
    return (
        f"matmuls: {flops / 1e9:.1f} GFLOP per update, {seconds * 1e3:.0f} ms per update at "
        f"{flops / seconds / 1e9:.1f} GFLOP/s; a 2048x2048 fp32 matmul here: {peak / 1e9:.1f} GFLOP/s"
    )


def _run_one(cmd: list[str], env: dict) -> dict:
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def side_by_side(args: argparse.Namespace) -> None:
    """``--rounds`` rounds of (ours, [ours --plain,] reference), each in a fresh process, interleaved; the median
    updates/s of each and their ratios."""
    env = dict(os.environ)
    pin: list[str] = []
    if args.threads:
        env |= {"OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads),
                "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
                if args.threads == 1 else env.get("XLA_FLAGS", "")}  # fmt: skip
        pin = ["taskset", "-c", ",".join(str(c) for c in range(args.threads))]
    sizes = [f"--batch={args.batch}", f"--latent={args.latent}", f"--steps={args.steps}", f"--warmup={args.warmup}"]
    ours = [*pin, sys.executable, __file__, "--json", *sizes, f"--width={args.width}", f"--critics={args.critics}"]
    runs = {"ours (torch)": ours}
    if args.with_plain:
        runs["ours (torch, plain)"] = [*ours, "--plain"]
    if args.reference_python:
        runs["reference (JAX)"] = [*pin, args.reference_python, str(Path(__file__).with_name("bench_qam_reference.py")),
                                   "--json", f"--qam_repo={args.qam_repo}", *sizes]  # fmt: skip
    rates: dict[str, list[float]] = {k: [] for k in runs}
    versions: dict[str, str] = {}
    for r in range(args.rounds):
        for name, cmd in runs.items():
            got = _run_one(cmd, env)
            rates[name].append(got["updates_per_s"])
            versions[name] = got.get("torch") or got.get("jax")
            print(f"round {r + 1}/{args.rounds} {name}: {got['updates_per_s']:.3f} updates/s", flush=True)
    median = {k: statistics.median(v) for k, v in rates.items()}
    print(f"\nbatch {args.batch}, latent {args.latent}, {args.steps} steps per run, "
          f"threads {args.threads or 'default'}, {args.rounds} interleaved rounds")  # fmt: skip
    print("| implementation | version | updates/s (median) | each run | ratio to the reference |")
    print("|---|---|---|---|---|")
    ref = median.get("reference (JAX)")
    for name, m in median.items():
        each = ", ".join(f"{v:.2f}" for v in rates[name])
        ratio = f"{m / ref:.2f}x" if ref else "-"
        print(f"| {name} | {versions[name]} | {m:.2f} | {each} | {ratio} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--latent", type=int, default=1024)
    ap.add_argument("--critics", type=int, default=10)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--plain", action="store_true", help="the update without the fast path")
    ap.add_argument(
        "--profile",
        action="store_true",
        help="print torch's profile of the timed updates (slows them) and the matmuls' GFLOP/s",
    )
    ap.add_argument("--json", action="store_true", help="one JSON line (for the side by side)")
    ap.add_argument("--rounds", type=int, default=0, help="side by side: interleaved rounds in fresh processes")
    ap.add_argument("--with_plain", action="store_true", help="side by side: add ours --plain to each round")
    ap.add_argument("--reference_python", help="side by side: the python of a venv with JAX (see the docstring)")
    ap.add_argument("--qam_repo", help="side by side: a checkout of github.com/ColinQiyangLi/qam")
    ap.add_argument("--threads", type=int, default=0, help="side by side: pin both to this many cores (0: default)")
    args = ap.parse_args()
    if args.reference_python and not args.qam_repo:
        raise SystemExit("--reference_python needs --qam_repo=<a checkout of github.com/ColinQiyangLi/qam>")
    if args.rounds:
        side_by_side(args)
        return
    got = measure(args)
    if args.json:
        print(json.dumps(got))
        return
    print(f"QAM head ({got['impl']}): {got['params_m']:.1f} M trainable params, batch {args.batch}, "
          f"width {args.width}x4, {args.critics} critics, latent {args.latent}, H*A 28, 10 flow steps, "
          f"device {args.device}, {got['threads']} threads")  # fmt: skip
    print(f"{got['updates_per_s']:.2f} updates/s ({1e3 / got['updates_per_s']:.0f} ms/update, mean of {args.steps})")


if __name__ == "__main__":
    main()

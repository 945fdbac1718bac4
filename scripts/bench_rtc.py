"""Benchmark: the arm's command stream under ``lerobot-rollout`` with sync inference vs real-time chunking (RTC).

Runs ``lerobot-rollout --strategy.type=base`` in this process twice on the simulated arm (``--robot.sim_arm=true``),
``--inference.type=sync`` then ``--inference.type=rtc``, with the same rl2 policy, and records every action the
control loop sends (``PiperXRobot.send_action``: time and requested joint targets, before the safety limiter) and every
planning call. Reports, per engine, from the first command on:

- the longest gap between two commands, in seconds and in control periods (sync: the planning time; RTC: the loop
  keeps sending from the queue while the next chunk is planned);
- the planning time per chunk (median);
- the joint jump at chunk boundaries (the first command of a new chunk against the one before) and inside chunks:
  largest and mean over commands of the largest joint's change, in rad, on the requested targets.

The policy is an rl2 checkpoint (``--policy_path``, e.g. a pipeline run's ``<run>/alpha/pretrained_model``: trained
base and heads, so the jumps mean something), or ``--pi0_proportioned``: pi0's widths with ``--depth`` layers and
paper-size heads, random weights (the gaps are meaningful, the jumps are not). Measure on idle cores::

    .venv/bin/python scripts/bench_rtc.py --policy_path <run>/alpha/pretrained_model --fps 10 --duration 20
    .venv/bin/python scripts/bench_rtc.py --pi0_proportioned --fps 0.5 --duration 200 --queue_threshold 45 \\
        --sync_n_action_steps 10 --feedback_timeout_s 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

TASK_NAME = "cube_in_toolbox"


def build_pi0_proportioned(work: Path, depth: int, image_size: int, reph: Path) -> Path:
    """An rl2 checkpoint on a pi0-proportioned base (two cameras), paper-size heads, random weights."""
    from lerobot_rl2 import RL2Config, RL2Policy, make_rl2_pre_post_processors
    from lerobot_rl2.bases.tiny import default_features, make_tiny_base, pi0_proportioned_spec

    inputs, outputs = default_features(7, 7, ("front", "wrist"), (image_size, image_size))
    base = make_tiny_base("pi0", work / "base", spec=pi0_proportioned_spec("pi0", depth), input_features=inputs,
                          output_features=outputs, chunk_size=50, num_steps=10, tokenizer_max_length=48)  # fmt: skip
    policy = RL2Policy(RL2Config(base_policy_path=str(base), rephrases_path=str(reph), push_to_hub=False))
    out = work / "rl2"
    policy.save_pretrained(out)
    for proc in make_rl2_pre_post_processors(policy.config):
        proc.save_pretrained(out)
    return out


def rollout(argv: list[str]) -> dict[str, list]:
    """One in-process ``lerobot-rollout``; the commands sent and the planning calls, timed."""
    from lerobot.policies.rtc.action_queue import ActionQueue
    from lerobot.scripts import lerobot_rollout

    from lerobot_rl2 import RL2Policy
    from lerobot_rl2.robot.piperx import MOTORS, PiperXRobot

    sent: list[tuple[float, list[float]]] = []
    plans: list[tuple[float, float]] = []
    merges: list[float] = []
    send, plan, merge = PiperXRobot.send_action, RL2Policy.predict_action_chunk, ActionQueue.merge

    def recorded_send(robot, action):
        sent.append((time.perf_counter(), [float(action[f"{m}.pos"]) for m in MOTORS]))
        return send(robot, action)

    def recorded_plan(policy, batch, **kwargs):
        t = time.perf_counter()
        out = plan(policy, batch, **kwargs)
        plans.append((t, time.perf_counter()))
        return out

    def recorded_merge(queue, *args, **kwargs):
        out = merge(queue, *args, **kwargs)
        merges.append(time.perf_counter())
        return out

    with mock.patch.object(PiperXRobot, "send_action", recorded_send), \
         mock.patch.object(RL2Policy, "predict_action_chunk", recorded_plan), \
         mock.patch.object(ActionQueue, "merge", recorded_merge), mock.patch.object(sys, "argv", argv):  # fmt: skip
        lerobot_rollout.main()
    # a new chunk takes over when the RTC engine merges it into its queue; under sync, when planning returns
    return {"sent": sent, "plans": plans, "chunk_starts": merges or [e for _, e in plans]}


def summarize(rec: dict[str, list], fps: float) -> dict[str, float]:
    """Gaps, planning times and joint jumps of one rollout (see the module docstring)."""
    times = np.array([t for t, _ in rec["sent"]])
    targets = np.array([a for _, a in rec["sent"]])[:, :6]
    if len(times) < 3:
        raise SystemExit(f"only {len(times)} commands were sent: lengthen --duration")
    gaps = np.diff(times)
    jumps = np.abs(np.diff(targets, axis=0)).max(1)  # jumps[i]: command i+1 against command i
    first_after = {int(np.searchsorted(times, t)) for t in rec["chunk_starts"][1:]}  # each new chunk's first command
    boundary = [jumps[i - 1] for i in first_after if 0 < i < len(times)]
    inside = [jumps[i - 1] for i in range(1, len(times)) if i not in first_after]
    return {
        "commands": len(times), "chunks": len(rec["plans"]), "longest_gap_s": float(gaps.max()),
        "longest_gap_periods": float(gaps.max() * fps), "median_gap_s": float(np.median(gaps)),
        "planning_s": statistics.median(e - s for s, e in rec["plans"]),
        "boundary_jump_max": float(max(boundary, default=0.0)), "inside_jump_max": float(max(inside, default=0.0)),
        "boundary_jump_mean": float(np.mean(boundary)) if boundary else 0.0,
        "inside_jump_mean": float(np.mean(inside)) if inside else 0.0,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy_path", help="an rl2 checkpoint directory")
    ap.add_argument("--pi0_proportioned", action="store_true", help="build a pi0-proportioned one (random weights)")
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--image_size", type=int, default=224, help="camera size (the checkpoint's input size)")
    ap.add_argument("--mode", default="compose_always")
    ap.add_argument("--prompts", type=int, default=8)
    ap.add_argument("--samples", type=int, default=5)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--queue_threshold", type=int, default=6, help="RTC plans when the queue holds this many or fewer")
    ap.add_argument("--sync_n_action_steps", type=int, default=None, help="actions executed per chunk under sync")
    ap.add_argument(
        "--feedback_timeout_s",
        type=float,
        default=0.25,
        help="--robot.feedback_timeout_s: raise it where planning starves the simulated arm's thread",
    )
    ap.add_argument("--output", type=Path, default=None, help="write the two summaries as JSON here")
    args = ap.parse_args()
    if bool(args.policy_path) == args.pi0_proportioned:
        raise SystemExit("give exactly one of --policy_path <rl2 checkpoint> and --pi0_proportioned")
    from lerobot_rl2.configs import bundled
    from lerobot_rl2.data.rephrases import load_rephrases
    from lerobot_rl2.robot.sim_arm import acquire_sim_arm, release_sim_arm
    from lerobot_rl2.sim.tasks import get_task

    work = Path(tempfile.mkdtemp(prefix="bench_rtc_"))
    instruction = get_task(TASK_NAME).instruction
    reph = work / "rephrases.json"
    known = load_rephrases(bundled("rephrases_piperx.yaml")).get(instruction, [])
    reph.write_text(json.dumps({instruction: (known + [f"{instruction} ({i})" for i in range(args.prompts)])}))
    ckpt = (
        build_pi0_proportioned(work, args.depth, args.image_size, reph) if args.pi0_proportioned else args.policy_path
    )
    one = "{c}: {{type: piperx_sim, camera: {c}, can_channel: CH, width: {s}, height: {s}, fps: {f}}}"
    cams = (
        "{" + ", ".join(one.format(c=c, s=args.image_size, f=int(max(args.fps, 1))) for c in ("front", "wrist")) + "}"
    )
    results = {}
    for engine in ("sync", "rtc"):
        ch = f"vbench{engine}"
        argv = ["lerobot-rollout", "--strategy.type=base", f"--inference.type={engine}", f"--policy.path={ckpt}",
                "--policy.device=cpu", f"--policy.mode={args.mode}", f"--policy.rephrases_path={reph}",
                f"--policy.sampling.num_prompts={args.prompts}", f"--policy.sampling.samples_per_prompt={args.samples}",
                "--robot.type=piperx", "--robot.id=bench", f"--robot.calibration_dir={work / 'cal'}",
                f"--robot.can_channel={ch}", "--robot.can_interface=virtual", "--robot.sim_arm=true",
                f"--robot.sim_task={TASK_NAME}", f"--robot.control_hz={args.fps}",
                f"--robot.cameras={cams.replace('CH', ch)}",
                f"--fps={args.fps}", f"--duration={args.duration}", f"--task={instruction}",
                f"--robot.feedback_timeout_s={args.feedback_timeout_s}", "--return_to_initial_position=false",
                "--play_sounds=false"]  # fmt: skip
        if engine == "rtc":
            argv += [f"--inference.queue_threshold={args.queue_threshold}",
                     f"--inference.rtc.execution_horizon={args.queue_threshold}"]  # fmt: skip
        elif args.sync_n_action_steps:
            argv.append(f"--policy.n_action_steps={args.sync_n_action_steps}")
        arm = acquire_sim_arm(ch, "piper", TASK_NAME, "new")
        try:
            results[engine] = summarize(rollout(argv), args.fps)
        finally:
            release_sim_arm(arm)
    print(f"\n{args.mode}, P={args.prompts} x S={args.samples}, {args.fps:g} Hz, {args.duration:g} s "
          f"({'pi0-proportioned, depth ' + str(args.depth) if args.pi0_proportioned else ckpt})")  # fmt: skip
    keys = list(results["sync"])
    print("| engine | " + " | ".join(keys) + " |\n|---|" + "---:|" * len(keys))
    for engine, r in results.items():
        print(f"| {engine} | " + " | ".join(f"{r[k]:.3g}" for k in keys) + " |")
    if args.output:
        machine = f"{len(os.sched_getaffinity(0))} CPU cores"
        record = {"args": {k: str(v) for k, v in vars(args).items()}, **results, "machine": machine}
        args.output.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
    # LeRobot's RTC thread can still be inside a replanning step (a minute on a large base) when the rollout ends; it
    # is not joined, and the interpreter's shutdown under it aborts the process. The results are written: leave now.
    sys.stdout.flush()
    os._exit(0)

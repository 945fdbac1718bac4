"""Which candidate does the verifier pick where ``compose_adaptive`` steers, and how do the episodes go with how
much steering it picked? At each replanning step the detector flagged, the VLA weight w of the chosen candidate
(w = 1: the base's velocity alone; each candidate's w is drawn from clip(N(0.5, 0.25), 0, 1)) against the weights of
the candidates it was chosen from.

    .venv/bin/python scripts/steering_choice.py --run=<rl2-pipeline output dir> [--output=<file.json>]

Reads the telemetry of every ``compose_adaptive`` run of the run's eval stage (``--policy.telemetry_dir``: the
weights of each step's candidates and the prompt and sample chosen) with the episodes' success and length; steps
that start after an episode's end are left out. Per split it prints and writes: steered episodes and steps; the
mean w of all candidates and of the chosen ones; the chosen candidate's mean rank among its step's candidates by w
(0: the most steered, 1: the least; 0.5: the verifier prefers neither); and the steered episodes' success by the w
chosen at their first flagged step (bins of w, Wilson intervals; w < 0.5 against w >= 0.5 by Fisher's exact test).
The w drawn at a step does not depend on the episode, so the first step's chosen w is close to randomly assigned:
it differs from a random draw only by what the verifier prefers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def step_choice(step: dict[str, Any], samples_per_prompt: int) -> tuple[float, float, float]:
    """One flagged step's (chosen w, mean w of its candidates, chosen rank by w in [0, 1]). The candidates' weights
    are listed prompt after prompt (P x S), so the chosen one is ``prompt_index * S + sample_index``."""
    w = np.asarray(step["weights"], dtype=float)
    if len(w) % samples_per_prompt:
        raise ValueError(f"{len(w)} candidate weights are not P x S with S = {samples_per_prompt}: give the "
                         "run's --policy.sampling.samples_per_prompt")  # fmt: skip
    chosen = w[step["prompt_index"] * samples_per_prompt + step["sample_index"]]
    below, tied = float((w < chosen).sum()), float((w == chosen).sum() - 1)
    rank = (below + tied / 2) / (len(w) - 1) if len(w) > 1 else 0.5
    return float(chosen), float(w.mean()), rank


W_BINS = (0.0, 0.25, 0.5, 0.75, 1.0)  # bins of the first flagged step's chosen w (the last one holds w = 1)


def choice_summary(episodes: list[dict[str, Any]], samples_per_prompt: int) -> dict[str, Any]:
    """Per split, what the verifier chose at the flagged steps (see the module doc). ``episodes``: dicts with
    ``split``, ``success`` and ``steps``, the episode's flagged steps (telemetry lines with ``weights``,
    ``prompt_index`` and ``sample_index``) inside the episode, in step order."""
    from lerobot_rl2.evidence.stats import fisher_exact

    out: dict[str, Any] = {}
    for split in sorted({e["split"] for e in episodes}):
        steered = [e for e in episodes if e["split"] == split and e["steps"]]
        if not steered:
            out[split] = {"episodes": 0, "steps": 0}
            continue
        flat = np.asarray([step_choice(s, samples_per_prompt) for e in steered for s in e["steps"]])
        first = np.asarray([step_choice(e["steps"][0], samples_per_prompt)[0] for e in steered])
        success = np.asarray([e["success"] for e in steered], dtype=bool)
        bins = np.digitize(first, W_BINS[1:-1])  # 0 .. len(W_BINS) - 2: w = 1 falls in the last bin
        low = first < 0.5
        out[split] = {
            "episodes": len(steered), "steps": len(flat),
            "candidates_w": round(float(flat[:, 1].mean()), 3), "chosen_w": round(float(flat[:, 0].mean()), 3),
            "chosen_rank": round(float(flat[:, 2].mean()), 3),
            "by_first_w": [{"w": [W_BINS[i], W_BINS[i + 1]], **_rate(success[bins == i])}
                           for i in range(len(W_BINS) - 1)],
            "first_w_below_half": _rate(success[low]), "first_w_from_half": _rate(success[~low]),
            "p_below_against_from_half": (round(fisher_exact(int(success[low].sum()), int(low.sum()),
                                                             int(success[~low].sum()), int((~low).sum())), 4)
                                          if low.any() and (~low).any() else None),
        }  # fmt: skip
    return out


def _rate(success: np.ndarray) -> dict[str, Any]:
    """Episodes, success (%) and its 95 % Wilson interval of a group of episodes."""
    from lerobot_rl2.evidence.stats import wilson_interval

    n, k = len(success), int(success.sum())
    if not n:
        return {"episodes": 0, "success": None, "interval": None}
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "success": round(100 * k / n, 1), "interval": [round(100 * lo, 1), round(100 * hi, 1)]}


def run_episodes(run: Path) -> tuple[list[dict[str, Any]], int]:
    """The steered steps of every ``compose_adaptive`` eval run of ``run``, per episode, and the run's S."""
    from lerobot_rl2.evidence.records import episode_steps, run_n_action_steps, run_records
    from lerobot_rl2.pipeline import Pipeline, PipelineConfig
    from lerobot_rl2.pipeline.runner import recorded_run

    made = recorded_run(run)
    if made is None:
        raise SystemExit(f"{run} holds no rl2-pipeline run: give --run=<its --output_dir>")
    pipe = Pipeline(PipelineConfig(output_dir=str(run), scale=made[1], suite=made[2]))
    episodes = []
    for where in sorted((run / "eval" / "compose_adaptive").glob("*/seed*")):  # every eval run, whatever its options
        task, seed = where.parent.name, int(where.name.removeprefix("seed"))
        split = "in_domain" if task in pipe.s.in_domain else "ood"
        records = run_records(where, suite=made[2], scale=made[1], task=task, mode="compose_adaptive",
                              seed_block="test", seed=seed, split=split)  # fmt: skip
        steps = episode_steps(where / "telemetry" / "telemetry.jsonl", [r["length"] for r in records],
                              run_n_action_steps(where))  # fmt: skip
        for r, ep in zip(records, steps, strict=False):
            episodes.append(
                {"split": split, "success": r["success"], "steps": [s for s in ep if s["branch"] == "compose"]}
            )
    if not episodes:
        raise SystemExit(f"{run}: its eval stage ran no compose_adaptive run")
    return episodes, pipe.s.samples_per_prompt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="an rl2-pipeline output dir whose eval stage ran compose_adaptive")
    ap.add_argument("--output", default=None, help="write the figures to this JSON file")
    args = ap.parse_args()
    episodes, s = run_episodes(Path(args.run))
    summary = choice_summary(episodes, s)
    print(json.dumps(summary, indent=2))
    if args.output:
        Path(args.output).write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()

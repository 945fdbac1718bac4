"""The OOD screen: how often the base alone (``vanilla``) solves each candidate OOD task on validation seeds, and which
candidates a run's table should hold, by a rule fixed before any screen is run.

RL² can only help where the base is partly competent: on a task the base never solves, no candidate of its own is a
success for the verifier to pick, and on one it always solves there is nothing to gain. The rule keeps a candidate
whose ``vanilla`` success rate lies in :data:`KEEP` (inclusive). The screen reads validation seeds only; its table is
written by :func:`screen_table` from the episode records alone (``scripts/screen_ood_tasks.py`` makes them).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

from lerobot_rl2.evidence.records import RecordError, load_episodes
from lerobot_rl2.evidence.stats import wilson_interval

KEEP = (0.10, 0.70)  # the vanilla success rates of a partly competent base, inclusive


def _rates(records: list[dict[str, Any]]) -> dict[str, tuple[str, int, int]]:
    """Per task, in first-seen order: (split, successes, episodes). Refuses records that are not the screen's."""
    out: dict[str, list] = defaultdict(lambda: ["", 0, 0])
    for r in records:
        if r["seed_block"] != "validation" or r["mode"] != "vanilla":
            where = f"{r['task']}: a {r['mode']} episode on {r['seed_block']} seeds"
            raise RecordError(f"{where}; the screen reads the base alone (vanilla) on validation seeds only "
                              "(scripts/screen_ood_tasks.py)")  # fmt: skip
        row = out[r["task"]]
        row[0], row[1], row[2] = r["split"], row[1] + int(r["success"]), row[2] + 1
    return {task: (split, k, n) for task, (split, k, n) in out.items()}


def kept_tasks(records: list[dict[str, Any]], keep: tuple[float, float] = KEEP) -> list[str]:
    """The OOD candidates whose ``vanilla`` success rate lies in ``keep`` (inclusive), in first-seen order."""
    lo, hi = keep
    return [t for t, (split, k, n) in _rates(records).items() if split == "ood" and lo <= k / n <= hi]


def screen_table(episodes: Path, categories: dict[str, str] | None = None, keep: tuple[float, float] = KEEP) -> str:
    """The screen's report (markdown) from an episodes file: each task's ``vanilla`` success with its 95 % Wilson
    interval, its category (``categories``: task → e.g. the sim's split name) and whether the rule keeps it."""
    records = load_episodes(episodes)
    rates, kept = _rates(records), set(kept_tasks(records, keep))
    seeds = sorted({r["env_seed"] for r in records})
    lines = [
        "# OOD screen: the base alone (`vanilla`) on validation seeds",
        "",
        f"Env seeds {seeds[0]}..{seeds[-1]} of the validation block; {len(records)} episodes. Rule, fixed before the "
        f"screen ran: an OOD candidate is kept when its success rate lies in [{100 * keep[0]:.0f} %, "
        f"{100 * keep[1]:.0f} %] (the base partly competent).",
        "",
        "| task | split | category | success (%) [95 % interval] | episodes | kept |",
        "|---|---|---|---|---|---|",
    ]
    for task, (split, k, n) in rates.items():
        lo, hi = wilson_interval(k, n)
        mark = ("yes" if task in kept else "no") if split == "ood" else "—"
        category = (categories or {}).get(task, "")
        lines.append(f"| {task} | {split} | {category} | {100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {n} "
                     f"| {mark} |")  # fmt: skip
    names = [t for t in rates if t in kept]
    lines += ["", f"Kept: {', '.join(names) if names else 'none'} ({len(names)} of "
              f"{sum(s == 'ood' for s, _, _ in rates.values())} candidates)."]  # fmt: skip
    return "\n".join(lines) + "\n"

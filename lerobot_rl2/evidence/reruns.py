"""Whether a rerun reproduces a published run: the episodes both records hold (the same task, mode, seed block and
env seed) compared one by one, and each cell's success in both.

An episode is reproduced when its success and its length (env steps) are the same: a sim episode whose actions
differ in the last bit somewhere usually ends at another step, so equal lengths are a much stronger check than equal
outcomes. ``scripts/compare_reruns.py`` writes the comparison of two episodes files.
"""

from __future__ import annotations

from typing import Any

from lerobot_rl2.evidence.records import SPLITS, RecordError
from lerobot_rl2.evidence.report import against_baseline

KEY = ("task", "mode", "seed_block", "env_seed")
CELL = ("task", "mode", "seed_block")


def compare_reruns(rerun: list[dict[str, Any]], published: list[dict[str, Any]]) -> dict[str, Any]:
    """Per cell (task, mode, seed block) of the episodes both hold: how many, how many reproduced (same success
    and length), how many changed outcome, and each side's successes; totals over all cells; per split and mode the
    paired difference in success with its exact McNemar test (:func:`against_baseline`); and per mode whether
    the two were made from checkpoints of the same fingerprint (it covers the checkpoint's config, which names the
    base by its path: a rerun in another output dir has another fingerprint even where its weights are the same).
    Raises :class:`RecordError` when they share no episode, or when a file holds one episode twice."""
    theirs = _by_key(published, "the published records")
    cells: dict[tuple, dict[str, int]] = {}
    fingerprints: dict[str, dict[str, set[str]]] = {}
    for r in _by_key(rerun, "the rerun's records").values():
        p = theirs.get(tuple(r[k] for k in KEY))
        if p is None:
            continue
        c = cells.setdefault(tuple(r[k] for k in CELL), dict.fromkeys(
            ("episodes", "reproduced", "outcome_changed", "rerun_successes", "published_successes"), 0))  # fmt: skip
        c["episodes"] += 1
        c["reproduced"] += r["success"] == p["success"] and r["length"] == p["length"]
        c["outcome_changed"] += r["success"] != p["success"]
        c["rerun_successes"] += r["success"]
        c["published_successes"] += p["success"]
        f = fingerprints.setdefault(r["mode"], {"rerun": set(), "published": set()})
        f["rerun"].add(r["fingerprint"])
        f["published"].add(p["fingerprint"])
    if not cells:
        raise RecordError("the rerun and the published records share no episode (task, mode, seed block, env seed): "
                          "rerun the published run's command on its seeds")  # fmt: skip
    total = {k: sum(c[k] for c in cells.values()) for k in next(iter(cells.values()))}
    splits = {s: list(dict.fromkeys(r["task"] for r in rerun if r["split"] == s)) for s in SPLITS}  # as report.py
    return {
        "cells": [{**dict(zip(CELL, key)), **c} for key, c in sorted(cells.items())],
        "total": total,
        "by_split": against_baseline(rerun, published, splits),
        "same_fingerprint": {m: f["rerun"] == f["published"] for m, f in sorted(fingerprints.items())},
    }


def reruns_markdown(comparison: dict[str, Any]) -> str:
    """The comparison as a Markdown table, one row per cell and a total."""
    lines = ["| task | mode | seed block | episodes | reproduced (success and length) | outcome changed | "
             "success, rerun | success, published |", "|---|---|---|---:|---:|---:|---:|---:|"]  # fmt: skip
    for c in [*comparison["cells"], {"task": "**all**", "mode": "", "seed_block": "", **comparison["total"]}]:
        n = c["episodes"]
        lines.append(f"| {c['task']} | {c['mode']} | {c['seed_block']} | {n} | {c['reproduced']} | "
                     f"{c['outcome_changed']} | {100 * c['rerun_successes'] / n:.1f} % | "
                     f"{100 * c['published_successes'] / n:.1f} % |")  # fmt: skip
    lines += ["", "Per split and mode, the rerun against the published run on the same initial states (exact McNemar "
              "test):", "", "| split | mode | pairs | only the rerun solved | only the published run | difference "
              "(points) | p |", "|---|---|---:|---:|---:|---:|---:|"]  # fmt: skip
    for split, per in comparison["by_split"].items():
        for m, c in per.items():
            lines.append(f"| {split} | {m} | {c['pairs']} | {c['only_reference']} | {c['only_other']} | "
                         f"{c['difference']:+.1f} | {c['p']:.3g} |")  # fmt: skip
    same = ", ".join(f"`{m}` {'yes' if s else 'no'}" for m, s in comparison["same_fingerprint"].items())
    note = "(as the records hold it; those of older code also cover the base's path)"
    return "\n".join([*lines, "", f"Same checkpoint fingerprint {note}: {same}.", ""])


def _by_key(records: list[dict[str, Any]], what: str) -> dict[tuple, dict[str, Any]]:
    out: dict[tuple, dict[str, Any]] = {}
    for r in records:
        key = tuple(r[k] for k in KEY)
        if key in out:
            raise RecordError(f"{what} hold the episode {dict(zip(KEY, key))} twice: give one run's episodes file")
        out[key] = r
    return out

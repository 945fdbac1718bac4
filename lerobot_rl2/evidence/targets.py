"""The targets a published run of RL² is measured against, and how far its report is from each, computed from the
report alone (:func:`lerobot_rl2.evidence.report.build_report`, with ``compose_adaptive`` the reference mode):

- **OOD gain**: on the OOD tasks, ``compose_adaptive`` beats the better of ``repeated`` / ``rephrase`` (the higher
  OOD average; a tie goes to the one it beats by less) by at least 10 points, paired, at exact-McNemar p < 0.01;
- **in-domain cost**: ``compose_adaptive`` is within 1 point of ``vanilla`` in-domain, and the interval says so:
  the 95 % interval of the paired difference (:func:`lerobot_rl2.evidence.stats.paired_difference_interval`) lies
  above −1 point;
- **steering kept**: on the OOD tasks ``compose_adaptive`` is not behind ``compose_always`` (paired difference ≥ 0);
- **size**: at least 200 episodes per (task, mode) cell, at least 2 in-domain and 6 OOD tasks.

Each target gets a row: what it asks, what the run measured, whether it is met, and by how much it falls short
(points, or episodes / tasks for the size; None when met).
"""

from __future__ import annotations

from typing import Any

from lerobot_rl2.evidence.stats import paired_difference_interval

ADAPTIVE = "compose_adaptive"  # the method's mode: the one the targets judge and whose detector flags are counted
OOD_GAIN_POINTS = 10.0
OOD_GAIN_P = 0.01
IN_DOMAIN_MARGIN_POINTS = 1.0
MIN_EPISODES_PER_CELL = 200
MIN_TASKS = {"in_domain": 2, "ood": 6}


def _row(target: str, measured: str, short_by: float, met: bool | None = None) -> dict[str, Any]:
    """``short_by``: how far the measure is from the target (<= 0: reached); ``met``: when more than that decides."""
    met = short_by <= 0 if met is None else met
    return {"target": target, "measured": measured, "met": met, "short_by": None if met else round(max(short_by, 0), 1)}


def _ood_gain(rep: dict[str, Any]) -> dict[str, Any] | None:
    ood, avg = rep["paired"].get("ood", {}), rep["averages"].get("ood", {})
    plain = [m for m in ("repeated", "rephrase") if m in ood and m in avg]
    if not plain:
        return None
    best = max(plain, key=lambda m: (avg[m]["rate"], -ood[m]["difference"]))
    c = ood[best]
    met = c["difference"] >= OOD_GAIN_POINTS and c["p"] < OOD_GAIN_P
    return _row(f"OOD: `{ADAPTIVE}` beats the better of `repeated` / `rephrase` by >= {OOD_GAIN_POINTS:.0f} points "
                f"at p < {OOD_GAIN_P}", f"{c['difference']:+.1f} points against `{best}`, p = {c['p']:.3g}",
                OOD_GAIN_POINTS - c["difference"], met)  # fmt: skip


def _in_domain_cost(rep: dict[str, Any]) -> dict[str, Any] | None:
    c = rep["paired"].get("in_domain", {}).get("vanilla")
    if c is None:
        return None
    lo, hi = (100 * x for x in paired_difference_interval(c["only_reference"], c["only_other"], c["pairs"]))
    return _row(f"in-domain: `{ADAPTIVE}` within {IN_DOMAIN_MARGIN_POINTS:.0f} point of `vanilla` (95 % interval of "
                f"the paired difference above −{IN_DOMAIN_MARGIN_POINTS:.0f})",
                f"{c['difference']:+.1f} points [{lo:+.1f}, {hi:+.1f}]", -IN_DOMAIN_MARGIN_POINTS - lo)  # fmt: skip


def _steering_kept(rep: dict[str, Any]) -> dict[str, Any] | None:
    c = rep["paired"].get("ood", {}).get("compose_always")
    if c is None:
        return None
    return _row(f"OOD: `{ADAPTIVE}` not behind `compose_always`", f"{c['difference']:+.1f} points, p = {c['p']:.3g}",
                -c["difference"])  # fmt: skip


def _size(rep: dict[str, Any]) -> list[dict[str, Any]]:
    n = min(c["n"] for per in rep["cells"].values() for c in per.values())
    rows = [_row(f">= {MIN_EPISODES_PER_CELL} episodes per (task, mode)", f"{n} episodes", MIN_EPISODES_PER_CELL - n)]
    for split, k in MIN_TASKS.items():
        have = len(rep["tasks"].get(split, []))
        rows.append(_row(f">= {k} {split} tasks", f"{have} tasks", k - have))
    return rows


def method_targets(rep: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of every target the report can judge: none unless ``compose_adaptive`` is its reference and every
    episode is of the test seed block (a pilot on validation seeds decides a choice; it is not the method's result)."""
    if rep["reference"] != ADAPTIVE or ADAPTIVE not in rep["modes"] or rep["seed_blocks"] != ["test"]:
        return []
    rows = [r for r in (_ood_gain(rep), _in_domain_cost(rep), _steering_kept(rep)) if r is not None]
    return rows + _size(rep)


def targets_markdown(rows: list[dict[str, Any]]) -> list[str]:
    """The targets as a table for ``results.md`` (no lines without targets)."""
    if not rows:
        return []
    lines = ["", "Targets (`lerobot_rl2/evidence/targets.py`), judged from the numbers above; short by: points "
             "(episodes or tasks for the size), 0 where only the p-value falls short:", "",
             "| target | measured | met | short by |", "|---|---|---|---|"]  # fmt: skip
    for r in rows:
        short = "" if r["short_by"] is None else f"{r['short_by']:g}"
        lines.append(f"| {r['target']} | {r['measured']} | {'yes' if r['met'] else 'no'} | {short} |")
    return lines

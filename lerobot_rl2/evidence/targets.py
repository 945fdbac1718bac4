"""The targets a published run of RL² is measured against, and how far its report is from each, computed from the
report alone (:func:`lerobot_rl2.evidence.report.build_report`, with ``compose_adaptive`` the reference mode).
Each suite has its own (:data:`SUITE_TARGETS`). On the PiperX sim:

- **OOD gain**: on the OOD tasks, ``compose_adaptive`` beats the better of ``repeated`` / ``rephrase`` (the higher
  OOD average; a tie goes to the one it beats by less) by at least 10 points, paired, at exact-McNemar p < 0.01;
- **in-domain cost**: ``compose_adaptive`` is within 1 point of ``vanilla`` in-domain, and the interval says so:
  the 95 % interval of the paired difference (:func:`lerobot_rl2.evidence.stats.paired_difference_interval`) lies
  above −1 point;
- **steering kept**: on the OOD tasks ``compose_adaptive`` is not behind ``compose_always`` (paired difference ≥ 0);
- **size**: at least 200 episodes per (task, mode) cell, at least 2 in-domain and 6 OOD tasks.

On Meta-World (its held-out tasks are the OOD split):

- **gain kept**: on the held-out tasks ``compose_adaptive`` keeps at least 80 % of ``compose_always``'s gain over
  ``vanilla`` (OOD averages; a ``compose_always`` that gains nothing leaves no gain to keep: not met);
- **in-domain cost**: as on the PiperX sim;
- **size**: at least 50 episodes per (task, mode) cell, the suite's 2 in-domain and 2 held-out tasks.

Each target gets a row: what it asks, what the run measured, whether it is met, and by how much it falls short
(points, or episodes / tasks for the size; None when met). A suite without targets of its own is judged by the
PiperX sim's.
"""

from __future__ import annotations

from typing import Any

from lerobot_rl2.evidence.stats import paired_difference_interval

ADAPTIVE = "compose_adaptive"  # the method's mode: the one the targets judge and whose detector flags are counted
OOD_GAIN_POINTS = 10.0
OOD_GAIN_P = 0.01
IN_DOMAIN_MARGIN_POINTS = 1.0
GAIN_KEPT_FRACTION = 0.8  # Meta-World: the share of compose_always's gain over vanilla compose_adaptive keeps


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


def _gain_kept(rep: dict[str, Any]) -> dict[str, Any] | None:
    avg = rep["averages"].get("ood", {})
    if not {"vanilla", "compose_always", ADAPTIVE} <= set(avg):
        return None
    always = avg["compose_always"]["rate"] - avg["vanilla"]["rate"]
    adaptive = avg[ADAPTIVE]["rate"] - avg["vanilla"]["rate"]
    kept = f"keeps {100 * adaptive / always:.0f} %" if always > 0 else "no gain to keep"
    met = always > 0 and adaptive >= GAIN_KEPT_FRACTION * always
    return _row(f"OOD: `{ADAPTIVE}` keeps >= {100 * GAIN_KEPT_FRACTION:.0f} % of `compose_always`'s gain over "
                f"`vanilla`", f"{adaptive:+.1f} points against `compose_always`'s {always:+.1f}: {kept}",
                GAIN_KEPT_FRACTION * always - adaptive, met)  # fmt: skip


def _size(rep: dict[str, Any], min_episodes: int, min_tasks: dict[str, int]) -> list[dict[str, Any]]:
    n = min(c["n"] for per in rep["cells"].values() for c in per.values())
    rows = [_row(f">= {min_episodes} episodes per (task, mode)", f"{n} episodes", min_episodes - n)]
    for split, k in min_tasks.items():
        have = len(rep["tasks"].get(split, []))
        rows.append(_row(f">= {k} {split} tasks", f"{have} tasks", k - have))
    return rows


# per suite: the target rows (each None where the report lacks its modes), episodes per cell, tasks per split
SUITE_TARGETS = {
    "piperx": ((_ood_gain, _in_domain_cost, _steering_kept), 200, {"in_domain": 2, "ood": 6}),
    "metaworld": ((_gain_kept, _in_domain_cost), 50, {"in_domain": 2, "ood": 2}),
}


def method_targets(rep: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of every target of the report's suite it can judge: none unless ``compose_adaptive`` is its
    reference and every episode is of the test seed block (a pilot on validation seeds decides a choice; it is not
    the method's result)."""
    if rep["reference"] != ADAPTIVE or ADAPTIVE not in rep["modes"] or rep["seed_blocks"] != ["test"]:
        return []
    judges, min_episodes, min_tasks = SUITE_TARGETS.get(rep["suite"], SUITE_TARGETS["piperx"])
    rows = [r for r in (judge(rep) for judge in judges) if r is not None]
    return rows + _size(rep, min_episodes, min_tasks)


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

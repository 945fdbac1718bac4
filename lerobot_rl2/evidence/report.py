"""``rl2-report``: the results of a run, computed from its episode records alone (``episodes.jsonl``).

Success rates with 95 % Wilson intervals per (task, mode) and per split (the split's episodes pooled), paired
comparisons of ``compose_adaptive`` (or another ``reference`` mode) against every other mode per split (episode by
episode: the same task, eval seed and episode index are the same initial state; exact McNemar test), and how often
the detector flagged ``compose_adaptive``'s episodes (at the first replanning step, ever, and how early it caught
the failures), how far the run is from each of the method's targets (:mod:`lerobot_rl2.evidence.targets`); with a
baseline run's records, each mode against the same mode there (the effect of what the two runs differ in). Writes
``results.md``, ``results.json`` and ``results.png``. ``run.json`` beside the episodes file, when present, adds
what the run chose before its test eval (α, verifier, the command) to the page; it changes no number.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

from lerobot_rl2.configuration_rl2 import MODES
from lerobot_rl2.evidence.records import SPLITS, load_episodes
from lerobot_rl2.evidence.stats import exact_mcnemar, wilson_interval
from lerobot_rl2.evidence.targets import ADAPTIVE, method_targets, targets_markdown

REFERENCE = "compose_adaptive"  # the mode every other is compared with, episode by episode (default)
RUN_INFO = "run.json"


def _rate(outcomes: list[bool]) -> dict[str, Any]:
    k, n = sum(outcomes), len(outcomes)
    lo, hi = wilson_interval(k, n)
    return {"n": n, "successes": k, "rate": 100 * k / n, "ci": [100 * lo, 100 * hi]}


def _paired(a: dict[tuple, bool], b: dict[tuple, bool]) -> dict[str, Any] | None:
    """``a`` vs ``b`` over the episodes both ran (keyed by task, seed, episode index)."""
    keys = sorted(set(a) & set(b))
    if not keys:
        return None
    only_a = sum(a[k] and not b[k] for k in keys)
    only_b = sum(b[k] and not a[k] for k in keys)
    return {"pairs": len(keys), "only_reference": only_a, "only_other": only_b,
            "difference": 100 * (only_a - only_b) / len(keys), "p": exact_mcnemar(only_a, only_b)}  # fmt: skip


def _flag_counts(adaptive: list[dict[str, Any]]) -> dict[str, Any]:
    """How often and how early the detector flagged these ``compose_adaptive`` episodes: at the first replanning
    step, ever, and split by outcome (a detector that flags the failures only late leaves the steering nothing to
    rescue): failures flagged with the median first flagged replanning step among them, successes flagged."""
    steps = [r["first_flagged_step"] for r in adaptive]
    ever = sum(s is not None for s in steps)
    failed = [r["first_flagged_step"] for r in adaptive if not r["success"]]
    failed_flagged = [s for s in failed if s is not None]
    return {"episodes": len(adaptive), "at_first_step": sum(s == 0 for s in steps), "ever": ever,
            "failures": len(failed), "failures_flagged": len(failed_flagged),
            "failures_median_first_step": statistics.median(failed_flagged) if failed_flagged else None,
            "successes_flagged": ever - len(failed_flagged)}  # fmt: skip


def against_baseline(records: list[dict[str, Any]], baseline: list[dict[str, Any]],
                     tasks: dict[str, list[str]]) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Each mode of ``records`` against the same mode of another run's records (``baseline``, e.g. without a lever),
    per split, over the episodes both ran from the same initial state (task and env seed)."""

    def by_key(rs: list[dict[str, Any]], mode: str, ts: list[str]) -> dict[tuple, bool]:
        return {(r["task"], r["env_seed"]): r["success"] for r in rs if r["mode"] == mode and r["task"] in ts}

    modes = [m for m in dict.fromkeys(r["mode"] for r in records) if any(b["mode"] == m for b in baseline)]
    out: dict[str, dict[str, Any]] = {}
    for split, ts in tasks.items():
        per = {m: p for m in modes if (p := _paired(by_key(records, m, ts), by_key(baseline, m, ts)))}
        if per:
            out[split] = per
    return out


def build_report(records: list[dict[str, Any]], run: dict[str, Any] | None = None, reference: str = REFERENCE,
                 baseline: list[dict[str, Any]] | None = None) -> dict[str, Any]:  # fmt: skip
    """Every number of the report, from ``records`` (see :mod:`lerobot_rl2.evidence.records`); ``reference``: the
    mode every other is compared with, episode by episode; ``baseline``: another run's records, each mode compared
    with its own there (:func:`against_baseline`)."""
    suites = sorted({r["suite"] for r in records})
    scales = sorted({r["scale"] for r in records})
    if len(suites) != 1 or len(scales) != 1:
        raise ValueError(f"the episodes mix suites {suites} / scales {scales}: report each run on its own")
    modes = sorted({r["mode"] for r in records}, key=lambda m: (MODES.index(m) if m in MODES else len(MODES), m))
    if reference != REFERENCE and reference not in modes:
        raise ValueError(f"reference mode {reference!r} has no episodes here; the episodes hold {modes}")
    tasks = {s: list(dict.fromkeys(r["task"] for r in records if r["split"] == s)) for s in SPLITS}
    outcome: dict[str, dict[tuple, bool]] = {m: {} for m in modes}
    for r in records:
        outcome[r["mode"]][(r["task"], r["seed"], r["episode_index"])] = r["success"]
    cells = {t: {m: _rate(v) for m in modes if (v := [o for k, o in outcome[m].items() if k[0] == t])}
             for ts in tasks.values() for t in ts}  # fmt: skip
    averages, paired, flagged = {}, {}, {}
    for split, ts in tasks.items():
        if not ts:
            continue
        averages[split] = {m: _rate(v) for m in modes if (v := [o for k, o in outcome[m].items() if k[0] in ts])}
        if reference in modes:
            ref = {k: o for k, o in outcome[reference].items() if k[0] in ts}
            paired[split] = {m: p for m in modes if m != reference and (p := _paired(ref, outcome[m]))}
        adaptive = [r for r in records if r["mode"] == ADAPTIVE and r["task"] in ts]
        if adaptive:
            flagged[split] = _flag_counts(adaptive)
    rep = {"suite": suites[0], "scale": scales[0], "modes": modes, "tasks": tasks,
           "seed_blocks": sorted({r["seed_block"] for r in records}), "seeds": sorted({r["seed"] for r in records}),
           "cells": cells, "averages": averages, "reference": reference, "paired": paired, "flagged": flagged,
           "run": run or {},
           **({"baseline": against_baseline(records, baseline, tasks)} if baseline else {})}  # fmt: skip
    targets = method_targets(rep)
    return {**rep, "targets": targets} if targets else rep


def _cell(c: dict[str, Any] | None) -> str:
    return "n/a" if c is None else f"{c['rate']:.1f} [{c['ci'][0]:.1f}, {c['ci'][1]:.1f}]"


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def report_markdown(rep: dict[str, Any]) -> str:
    """The report as a page: the table, the paired comparisons, the detector's flags, the run's choices."""
    modes, run, ref = rep["modes"], rep["run"], rep["reference"]
    n = sorted({c["n"] for per in rep["cells"].values() for c in per.values()})
    lines = [f"# RL² on {run.get('suite_title', rep['suite'])} — success rate (%), `--scale={rep['scale']}`", "",
             f"Success rate with its 95 % Wilson interval; {'/'.join(map(str, n))} episodes per cell (eval seeds "
             f"{rep['seeds']} of the {' and '.join(rep['seed_blocks'])} seed block). The averages pool the split's "
             "episodes.", "",
             "| task | split | " + " | ".join(f"`{m}`" for m in modes) + " |",
             "|---|---|" + "---|" * len(modes)]  # fmt: skip
    for split, tasks in rep["tasks"].items():
        for t in tasks:
            lines.append(f"| {t} | {split} | " + " | ".join(_cell(rep["cells"][t].get(m)) for m in modes) + " |")
    for split, avg in rep["averages"].items():
        lines.append(f"| **average** | {split} | " + " | ".join(f"**{_cell(avg.get(m))}**" for m in modes) + " |")
    if rep["paired"]:
        lines += ["", f"Paired, episode by episode (same task, seed and initial state): `{ref}` against each "
                  "mode; exact McNemar test on the episodes only one of the two solved.", "",
                  f"| split | other mode | pairs | only `{ref}` | only other | difference (points) | p |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for split, per in rep["paired"].items():
            for m, c in per.items():
                lines.append(f"| {split} | `{m}` | {c['pairs']} | {c['only_reference']} | {c['only_other']} | "
                             f"{c['difference']:+.1f} | {_p(c['p'])} |")  # fmt: skip
    if "baseline" in rep:
        lines += ["", f"Against the baseline run (`{run.get('baseline', 'baseline')}`): each mode against the same "
                  "mode there, episode by episode from the same initial state (task and env seed); exact McNemar "
                  "test.", "",
                  "| split | mode | pairs | only this run | only baseline | difference (points) | p |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for split, per in rep["baseline"].items():
            for m, c in per.items():
                lines.append(f"| {split} | `{m}` | {c['pairs']} | {c['only_reference']} | {c['only_other']} | "
                             f"{c['difference']:+.1f} | {_p(c['p'])} |")  # fmt: skip
    if rep["flagged"]:
        lines += ["", f"Episodes of `{ADAPTIVE}` the detector flagged (steering on): "
                  + "; ".join(_flags_text(split, f) for split, f in rep["flagged"].items()) + "."]  # fmt: skip
    lines += targets_markdown(rep.get("targets", []))
    for mode, why in run.get("not_evaluated", {}).items():
        lines += ["", f"`{mode}` was not evaluated ({why})."]
    lines += _choices_lines(run)
    return "\n".join(lines) + "\n"


def _choices_lines(run: dict[str, Any]) -> list[str]:
    lines = []
    if run.get("verifier"):
        lines += ["", f"Candidates ranked by the {run['verifier']} verifier."]
    if run.get("adaptive_fallback"):
        what = "`rephrase`'s candidates" if run["adaptive_fallback"] == "rephrase" else "the base alone"
        lines += ["", f"Where the detector does not flag, `{REFERENCE}` runs {what} "
                  f"(`--adaptive_fallback={run['adaptive_fallback']}`), and the detector learnt from rollouts in that "
                  "mode."]  # fmt: skip
    alpha = run.get("alpha") or {}
    if run.get("novelty_alpha") is not None:
        where = "" if alpha.get("unswept") else ", in the alpha stage's runs too"
        lines += ["", f"The detector's gate also runs the first-step novelty test (`--novelty_alpha="
                  f"{run['novelty_alpha']}`): a flag from either steers{where}."]  # fmt: skip
    if alpha.get("unswept"):
        lines += ["", f"Detector α: the detector's pick by balanced accuracy, {alpha['alpha']}, not swept "
                  f"({alpha['unswept']})."]  # fmt: skip
    if alpha.get("chosen"):
        lines += ["", f"Detector α, chosen before the test eval on validation seeds (from `--seed={alpha['seed']}`): "
                  "each in-domain task's own band by its own runs, the combined band (instructions without a band "
                  "of their own) by the unseen wordings' runs. Of each group's top α by the detector's balanced "
                  "accuracy the best `compose_adaptive` success (%) wins; a tie goes to the larger α where "
                  "`compose_always` beat `vanilla` there, to the smaller where it lost."]  # fmt: skip
        for g, m in alpha["success"].items():
            tried = ", ".join(f"{a}: {m[f'alpha{a}']:.1f}" for a in alpha["ranked"][g])
            lines.append(f"- {g}: α = {alpha['chosen'][g]} ({tried}; `vanilla` {m['vanilla']:.1f}, "
                         f"`compose_always` {m['compose_always']:.1f}).")  # fmt: skip
    if run.get("command"):
        lines += ["", f"Command: `{run['command']}`; report: `rl2-report --episodes=<output_dir>/episodes.jsonl`."]
    code = run.get("code") or {}
    if code.get("commit"):
        dirty = " with uncommitted changes" if code.get("uncommitted_changes") else ""
        lines += ["", f"Code: commit `{code['commit'][:12]}`{dirty}."]
    return lines


def _flags_text(split: str, f: dict[str, Any]) -> str:
    median = f["failures_median_first_step"]
    when = "" if median is None else f", from replanning step {median:g} (median)"
    return (
        f"{split}: {f['at_first_step']} of {f['episodes']} at the first replanning step, {f['ever']} ever: "
        f"{f['failures_flagged']} of its {f['failures']} failures{when}, {f['successes_flagged']} of its "
        f"{f['episodes'] - f['failures']} successes"
    )


def write_report(episodes: Path, output_dir: Path | None = None, reference: str = REFERENCE,
                 baseline: Path | None = None) -> Path:  # fmt: skip
    """Compute the report of ``episodes`` (with ``run.json`` beside it, if any; ``baseline``: another run's episodes
    file, see :func:`against_baseline`) and write ``results.md``, ``results.json`` and ``results.png`` to
    ``output_dir`` (default: the episodes file's folder)."""
    from lerobot_rl2.evidence.plotting import plot_report

    episodes = Path(episodes)
    out = Path(output_dir) if output_dir else episodes.parent
    out.mkdir(parents=True, exist_ok=True)
    info = episodes.parent / RUN_INFO
    run = json.loads(info.read_text()) if info.is_file() else {}
    base = None
    if baseline is not None:
        base = load_episodes(Path(baseline))
        run = {**run, "baseline": str(baseline)}
    rep = build_report(load_episodes(episodes), run or None, reference, base)
    (out / "results.json").write_text(json.dumps(rep, indent=2) + "\n")
    (out / "results.md").write_text(report_markdown(rep))
    plot_report(rep, out / "results.png")
    return out / "results.md"

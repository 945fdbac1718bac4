"""Choose ``--adaptive_fallback`` on validation seeds: two rl2-pipeline runs that differ only in it, compared on their
alpha stages (validation seed block), never on test seeds.

    .venv/bin/python scripts/compare_fallbacks.py --runs vanilla=<dir A> rephrase=<dir B> --output <file.md>

The rule, fixed before either run's results were read: each run's score is the mean, over its alpha stage's groups
(each in-domain task with a band of its own, and the combined band's unseen wordings), of ``compose_adaptive``'s
success at the α that group chose; the higher score wins, a tie goes to ``vanilla`` (an unflagged step then runs the
base's one sample instead of P x S candidates and the verifier).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def score(run: Path) -> tuple[float, dict[str, float]]:
    """The run's validation score and each group's success at its chosen α."""
    done = json.loads((run / "alpha.done.json").read_text())
    if not done.get("chosen"):
        raise SystemExit(f"{run}: its alpha stage chose no α ({done}); run rl2-pipeline --stages=[...,alpha] first")
    per = {g: done["success"][g][f"alpha{a}"] for g, a in done["chosen"].items()}
    return sum(per.values()) / len(per), per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs=2, required=True, help="fallback=<rl2-pipeline output dir>, for both fallbacks")
    ap.add_argument("--output", type=Path)
    args = ap.parse_args()
    runs = dict(r.split("=", 1) for r in args.runs)
    if set(runs) != {"vanilla", "rephrase"}:
        raise SystemExit(f"--runs: give vanilla=<dir> rephrase=<dir>, got {sorted(runs)}")
    scores = {fb: score(Path(d)) for fb, d in runs.items()}
    winner = "rephrase" if scores["rephrase"][0] > scores["vanilla"][0] else "vanilla"
    lines = ["| `--adaptive_fallback` | score | " + " | ".join(scores["vanilla"][1]) + " |",
             "|---|---|" + "---|" * len(scores["vanilla"][1])]  # fmt: skip
    for fb, (total, per) in scores.items():
        lines.append(f"| `{fb}` | {total:.1f} | " + " | ".join(f"{per.get(g, float('nan')):.1f}"
                                                           for g in scores["vanilla"][1]) + " |")  # fmt: skip
    lines += ["", f"Chosen: `{winner}` (the higher score; a tie goes to `vanilla`)."]
    page = "\n".join(lines) + "\n"
    print(page)
    if args.output:
        args.output.write_text(page)


if __name__ == "__main__":
    main()

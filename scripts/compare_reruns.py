"""Does a rerun reproduce a published run? Its episodes compared one by one with the published records.

    .venv/bin/python scripts/compare_reruns.py --rerun=<dir>/episodes.jsonl \\
        --published=docs/results/<run>/episodes.jsonl [--output=<file>.json]

Prints a table per cell (task, mode, seed block): the episodes both hold, how many came out the same (success and
length), how many changed outcome, and each side's success rate (``lerobot_rl2/evidence/reruns.py``). With
``--output`` it writes the comparison as JSON, with both files' paths as given, and the table beside it (``.md``);
``tests/unit/evidence/test_reruns.py`` checks that every committed ``reruns.json`` under ``docs/results/`` is what
its files give.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_rl2.evidence.records import load_episodes
from lerobot_rl2.evidence.reruns import compare_reruns, reruns_markdown


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rerun", type=Path, required=True, help="the rerun's episodes.jsonl")
    ap.add_argument("--published", type=Path, required=True, help="the published run's episodes.jsonl")
    ap.add_argument("--output", type=Path, default=None, help="write the comparison here (.json, and .md beside it)")
    args = ap.parse_args()
    comparison = compare_reruns(load_episodes(args.rerun), load_episodes(args.published))
    table = reruns_markdown(comparison)
    print(table)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        files = {"rerun": str(args.rerun), "published": str(args.published)}  # as given: run it from the repo's root
        args.output.write_text(json.dumps({**files, **comparison}, indent=1) + "\n")
        args.output.with_suffix(".md").write_text(table)


if __name__ == "__main__":
    main()

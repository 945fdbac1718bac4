"""``rl2-report``: success rates (95 % Wilson intervals) and paired tests of a run, from its episode records alone::

    rl2-report --episodes=outputs/rl2_pipeline/episodes.jsonl [--output_dir=<folder>] [--reference=compose_always] \
        [--baseline=<another run>/episodes.jsonl]

Writes ``results.md``, ``results.json`` and ``results.png`` (default: beside the episodes file) and prints the page.
``run.json`` beside the episodes file (the pipeline writes it) adds the run's choices to the page. See
:mod:`lerobot_rl2.evidence.report`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import draccus


@dataclass
class ReportConfig:
    episodes: str = ""  # an episodes.jsonl (rl2-pipeline's <output_dir>/episodes.jsonl, or docs/results/*/)
    output_dir: str | None = None  # default: the episodes file's folder
    reference: str = "compose_adaptive"  # the mode every other is compared with, episode by episode
    # another run's episodes.jsonl (e.g. without a lever): each mode against the same mode there, episode by episode
    baseline: str | None = None


def run(cfg: ReportConfig) -> Path:
    from lerobot_rl2.evidence.records import RecordError
    from lerobot_rl2.evidence.report import write_report

    if not cfg.episodes:
        raise SystemExit("rl2-report: give --episodes=<path to episodes.jsonl>")
    try:
        return write_report(Path(cfg.episodes), Path(cfg.output_dir) if cfg.output_dir else None, cfg.reference,
                            Path(cfg.baseline) if cfg.baseline else None)  # fmt: skip
    except (RecordError, ValueError) as e:
        raise SystemExit(f"rl2-report: {e}") from None


def main() -> None:
    print(run(draccus.parse(ReportConfig)).read_text())


if __name__ == "__main__":
    main()

"""``rl2-pipeline``: demos → base VLA → latents → steering head → detector → lerobot-eval → results table.

::

    rl2-pipeline                                  # the suite's default scale (small_strong): 2 CPU cores
    rl2-pipeline --scale=smoke --output_dir=outputs/rl2_smoke
    rl2-pipeline --stages='[eval,report]'         # run some stages alone (earlier ones must be done)

Re-running resumes: finished stages are skipped, and inside a stage finished work is (demos, rollouts, eval runs,
interrupted lerobot-train runs). See :mod:`lerobot_rl2.pipeline`.
"""

from __future__ import annotations

import logging

import draccus

from lerobot_rl2.pipeline import Pipeline, PipelineConfig


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    cfg = draccus.parse(PipelineConfig)
    out = Pipeline(cfg).run()
    if out.is_file():
        print(f"results: {out}")
    else:
        print(f"stages {cfg.stages} done in {cfg.output_dir}; no results yet: the report stage writes {out.name}")


if __name__ == "__main__":
    main()

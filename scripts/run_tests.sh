#!/usr/bin/env bash
# The README's test command: set up the venv (if needed), lint, and run the whole test-suite offline.
# Usage: bash scripts/run_tests.sh [extra pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" TOKENIZERS_PARALLELISM=false
# Two pytest-xdist workers of one torch thread each (RL2_TEST_WORKERS=0: one process, torch's default threads). The
# tests' models are tiny and a second torch thread barely helps them; a second worker keeps the second core busy. On
# this 2-core machine pytest took 17 min 45 s this way and 23 min 55 s in one process (two runs, idle cores).
workers="${RL2_TEST_WORKERS:-2}"
if [ "$workers" -gt 0 ]; then
  export OMP_NUM_THREADS=1
  set -- -n "$workers" --dist=loadfile --no-loadscope-reorder "$@"  # files in the order tests/conftest.py gives
fi
.venv/bin/ruff check .
.venv/bin/ruff format --check .
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests: that is a bug in this repository, not a pass." >&2
  exit 1
fi
exit "$rc"

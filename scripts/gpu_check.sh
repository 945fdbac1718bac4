#!/usr/bin/env bash
# The project's GPU check: one command, one report (<output>/gpu_check.md); the CPU fallback without a GPU.
#   bash scripts/gpu_check.sh [--output outputs/gpu_check] [--smoke]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
exec "$PY" scripts/gpu_check.py "$@"

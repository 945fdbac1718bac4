#!/usr/bin/env bash
# The README's main command: set up the venv (if needed) and run the RL² demo offline.
# Usage: bash scripts/run_demo.sh [--output_dir=outputs/demo]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" TOKENIZERS_PARALLELISM=false
exec .venv/bin/rl2-demo "$@"

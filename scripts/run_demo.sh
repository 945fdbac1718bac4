#!/usr/bin/env bash
# The README's main command: set up the venv (if needed) and run the whole RL² pipeline offline at the default
# scale (--scale=small_strong: demos -> base VLA -> latents -> steering head -> detector -> verifier -> lerobot-eval ->
# results table), printing the table at the end. Re-running resumes; arguments go to rl2-pipeline.
# Usage: bash scripts/run_demo.sh [--output_dir=outputs/rl2_pipeline] [--scale=smoke|small|small_strong|paper] [...]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" TOKENIZERS_PARALLELISM=false
exec .venv/bin/rl2-pipeline "$@"

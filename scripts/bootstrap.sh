#!/usr/bin/env bash
# Create ./.venv with Python 3.12 and install this project (with its test tools) into it.
# Idempotent: re-running after a change of pyproject.toml reinstalls; otherwise it returns at once.
# Usage: bash scripts/bootstrap.sh            (VENV=/path/to/venv to put the venv elsewhere)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"

find_python312() {
  local c
  for c in "${PYTHON:-}" python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    [ -n "$c" ] || continue
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
      command -v "$c"; return 0
    fi
  done
  # pyenv installs that are not the global version
  for c in "$HOME"/.pyenv/versions/3.12*/bin/python3.12; do
    if [ -x "$c" ]; then echo "$c"; return 0; fi
  done
  return 1
}

stamp="$VENV/.rl2-install-stamp"
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ -x "$VENV/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi

if [ ! -x "$VENV/bin/python" ]; then
  PY="$(find_python312)" || { echo "error: Python 3.12 not found (LeRobot 0.6 needs it). Install it, or set PYTHON=/path/to/python3.12." >&2; exit 1; }
  echo "[bootstrap] creating $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
echo "[bootstrap] installing lerobot_policy_rl2 and its dependencies into $VENV (first time: a few minutes)"
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet -e ".[dev]"
"$VENV/bin/python" -c "import lerobot_policy_rl2; from lerobot.configs.policies import PreTrainedConfig; PreTrainedConfig.get_choice_class('rl2')"
echo "$want" > "$stamp"
echo "[bootstrap] done"

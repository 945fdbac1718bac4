"""The package stays readable: no module over ~400 lines, no function over ~60 (``scripts/check_shape.py``), and
importing the package's top level pulls in none of the pipeline (a policy user needs none of it)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def test_every_module_and_function_is_within_its_budget():
    spec = importlib.util.spec_from_file_location("check_shape", REPO / "scripts" / "check_shape.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.over_budget(400, 60) == []


def test_importing_the_policy_loads_no_pipeline_code():
    code = "import sys, lerobot_rl2; print(sorted(m for m in sys.modules if m.startswith('lerobot_rl2.pipeline')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip() == "[]"

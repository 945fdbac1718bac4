"""scripts/gpu_check.sh's CPU fallback (what CI can run): every check passes, the report has its sections, and the
checks' scratch folder is removed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_the_gpu_check_runs_its_cpu_fallback_and_writes_the_report(tmp_path):
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    env = {**os.environ, "PYTHON": sys.executable, "CUDA_VISIBLE_DEVICES": "",  # the fallback even on a GPU machine
           "TMPDIR": str(scratch)}  # fmt: skip
    r = subprocess.run(["bash", str(REPO / "scripts" / "gpu_check.sh"), f"--output={tmp_path}", "--smoke"],
                       capture_output=True, text=True, env=env, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert not [p.name for p in scratch.iterdir() if p.name.startswith("rl2_gpu_check_")]  # its checkpoints: gone
    report = (tmp_path / "gpu_check.md").read_text()
    assert "Device: CPU" in report and "the CPU fallback" in report and "Sizes: smoke" in report
    rows = [line for line in report.splitlines() if line.startswith("| every mode") or line.startswith("| vanilla")
            or line.startswith("| QAM training")]  # fmt: skip
    assert len(rows) == 2 + 2 and all("| pass |" in row for row in rows), rows  # smoke: the pi0 base's modes
    for dtype in ("float32", "bfloat16"):
        assert f"every mode, pi0, {dtype} base, cpu | pass | 8 modes" in report
    assert "## Latency (rl2-bench, ms)" in report and "| B=1 | B=8 | B=40 |" in report
    assert "The paper's pi0 alone (RTX 5090, ms)" in report
    assert "## QAM training" in report and "updates/s (smoke sizes)" in report

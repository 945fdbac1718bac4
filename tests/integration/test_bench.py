"""``rl2-bench`` writes its latency table (one row per component, one column per batch size) — the format, not
the timings."""

from __future__ import annotations

import re


def test_rl2_bench_writes_a_markdown_table(tmp_path):
    from lerobot_rl2.scripts.bench import BenchConfig, run

    out = tmp_path / "bench.md"
    text = run(BenchConfig(batch_sizes=[1, 4], repeats=1, device="cpu", output=str(out)))
    assert out.read_text() == text
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows[0] == "| component | B=1 | B=4 |"
    assert [r.split(" | ")[0][2:] for r in rows[1:]] == [
        "base VLA (B chunks, shared prefix)", "steering head (B blocks)", "verifier: critic (B scores)",
        "detector: LSTM step (B latents)",
    ]  # fmt: skip
    assert all(len(re.findall(r"\| \d+\.\d ", r + " ")) == 2 for r in rows[1:])

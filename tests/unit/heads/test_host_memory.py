"""keep_freed_memory: freed activations serve the next allocations instead of being faulted in again."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

# Rounds of 8 activations of 5 MiB, allocated, written and freed. glibc's thresholds adapt to what the process did
# before, so both runs start from its initial ones, fixed (128 KiB): then every activation is mapped and unmapped and
# each round faults all of them in again, unless keep_freed_memory raised the thresholds.
_ROUNDS = """
import resource, sys, torch
from lerobot_rl2.heads.host_memory import keep_freed_memory
if sys.argv[1] == "kept":
    assert keep_freed_memory() and keep_freed_memory()
def round_():
    xs = [torch.empty(5 << 18).fill_(1.0) for _ in range(8)]
    del xs
round_()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    round_()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    env = {**os.environ, "GLIBC_TUNABLES": "glibc.malloc.mmap_threshold=131072:glibc.malloc.trim_threshold=131072"}
    out = subprocess.run([sys.executable, "-c", _ROUNDS, mode], capture_output=True, text=True, check=True, env=env)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's allocator thresholds")
def test_kept_memory_is_reused_without_page_faults():
    default, kept = _faults("default"), _faults("kept")
    pages = 10 * 8 * (5 << 20) // 4096  # what faulting every activation in again would take
    assert default > pages * 9 // 10, default
    assert kept < pages // 20, kept

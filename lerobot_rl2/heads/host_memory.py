"""Keep freed host memory in the process while the steering head trains on CPU.

glibc serves an allocation above its mmap threshold (128 KiB at start, adapting up to 32 MiB) with a fresh ``mmap``
and unmaps it on free, and it returns the heap's free top to the OS above its trim threshold; memory allocated again
is then page-faulted in, page by page. A QAM update allocates and frees hundreds of activations of 1–10 MiB, and those
faults take a visible share of an update on CPU (``scripts/bench_qam.py --with_plain`` measures the update with and
without its fast path, this included). Fixing both thresholds high lets freed
blocks serve the next allocations. JAX (the reference QAM) keeps a pool of its own and needs none of this.
"""

from __future__ import annotations

import ctypes
import platform

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 32 << 20  # glibc's largest on 64-bit: allocations up to 32 MiB come from the heap
TRIM_THRESHOLD = 1 << 30  # the heap keeps up to 1 GiB of free memory at its top

_kept: bool | None = None  # None: not tried yet


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (tried once). Process-wide: the resident size stays
    near its peak instead of falling between updates. Returns whether the thresholds are set (False off glibc)."""
    global _kept
    if _kept is None:
        libc = ctypes.CDLL(None) if platform.libc_ver()[0] == "glibc" else None
        _kept = bool(
            libc and libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) and libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
        )
    return _kept

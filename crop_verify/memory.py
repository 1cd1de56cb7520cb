"""Keep freed memory in the process instead of handing it back to the kernel after every batch.

glibc's malloc serves large blocks with mmap and returns freed heap above 128 KB to the kernel, so every batch of
the verifier's bound passes (arrays of tens of MB, freed and allocated again at the same sizes) pays the page faults
of fresh memory: a third of a verify run's time went to the kernel (benchmarks/README.md, "Allocator"). Raising the
two thresholds keeps those blocks in the heap for reuse. The console commands call ``keep_freed_memory`` at start;
importing the package changes nothing.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20
"""Blocks up to this size come from the heap (glibc's largest allowed value on 64-bit)."""
TRIM_THRESHOLD = 1 << 30
"""Free memory at the top of the heap is kept up to this size."""


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; False where there is no glibc ``mallopt`` (macOS,
    Windows) or it refused a value, in which case nothing changed but speed."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1

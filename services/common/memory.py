"""Process-wide memory allocator settings for the learners.

A training step allocates and frees tensors of tens of MB. glibc serves blocks above its mmap
threshold with fresh mmap()s and gives them back on free(), so every step page-faults its
temporaries in again: measured here, it made one step in ten twice as slow (p90 34 ms against a
15 ms median for the paper preset). Raising the mmap and trim thresholds keeps freed memory in the
heap for reuse (p90 16 ms). The price is a resident set that does not shrink after a peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory(threshold: int = 1 << 30) -> bool:
    """Ask glibc's malloc to keep freed blocks up to ``threshold`` bytes; False where not glibc."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mmap_ok = libc.mallopt(M_MMAP_THRESHOLD, threshold)
        return bool(mmap_ok) and bool(libc.mallopt(M_TRIM_THRESHOLD, threshold))
    except (OSError, AttributeError, TypeError):
        return False

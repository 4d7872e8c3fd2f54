"""Memory settings for the learners: malloc thresholds and huge pages for the replay store.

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


def release_freed_memory() -> bool:
    """Hand freed heap memory back to the system (glibc's malloc_trim), e.g. after a large upload a
    long-running server will not see again; False where not glibc."""
    try:
        return bool(ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim(0))
    except (OSError, AttributeError, TypeError):
        return False


MADV_HUGEPAGE = 14
HUGE_PAGE = 1 << 21


def advise_huge_pages(tensor: "torch.Tensor") -> bool:  # noqa: F821, UP037 - torch is imported by the caller
    """Ask the kernel to back a large, not yet touched tensor with 2 MB pages (madvise).

    Replay sampling reads ~10,000 random rows of a multi-GB store per training step; with 4 KB
    pages nearly every row is also a TLB miss. Measured here on a full paper-preset replay: 13 ms
    a sample with 4 KB pages, 8 ms with huge pages. Call before the tensor is first written.
    False where the kernel or libc does not offer it (nothing else changes).
    """
    start = (tensor.data_ptr() + HUGE_PAGE - 1) & ~(HUGE_PAGE - 1)
    end = (tensor.data_ptr() + tensor.numel() * tensor.element_size()) & ~(HUGE_PAGE - 1)
    if end <= start:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        return libc.madvise(ctypes.c_void_p(start), ctypes.c_size_t(end - start), MADV_HUGEPAGE) == 0
    except (OSError, AttributeError, TypeError):
        return False

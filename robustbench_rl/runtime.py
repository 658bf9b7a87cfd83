"""Process-wide CPU settings for training and evaluation, applied by every ``robustbench`` command and
every worker process it starts.

- **Freed memory stays in the heap.** glibc returns a freed block of more than its mmap threshold to the
  OS, and the next tensor of that size faults in fresh zeroed pages. Its threshold adapts upwards, but
  only as far as the freeing pattern lets it, and the heap's top is trimmed past twice that. DR-SAC's
  sample path allocates and frees tensors of several MB every chunk: with the defaults about half of
  its time went to page faults (measured: 53 ms per step's sample path, 25 ms with the settings here,
  1 thread). Both thresholds are set, which also fixes them (glibc stops adapting once either is set).
- **Denormal floats are flushed to zero** (FTZ/DAZ). Adam's second moment of gradients below 1e-19
  squares into the denormal range, where every x86 float operation is 10-100x slower: the fused Adam
  step of a 256-wide MLP measured 7x slower on such gradients. The change to any value is below 1e-38.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 * 2**20  # blocks below this come from the heap and are reused there
TRIM_THRESHOLD = 512 * 2**20  # free memory kept at the heap's top before it goes back to the OS


def _libc():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "mallopt") else None


def tune_process() -> dict[str, bool]:
    """Apply both settings to this process; returns which took effect (glibc only for the first)."""
    import torch

    libc = _libc()
    heap = bool(libc) and bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return {"malloc_thresholds": heap, "flush_denormal": bool(torch.set_flush_denormal(True))}

"""Process-wide CPU settings for training and evaluation, applied by every ``robustbench`` command and
every worker process it starts.

- **Freed memory stays in the heap.** glibc returns a freed block of more than its mmap threshold to the
  OS, and the next tensor of that size faults in fresh zeroed pages. Its threshold adapts upwards, but
  only as far as the freeing pattern lets it, and the heap's top is trimmed past twice that. DR-SAC's
  sample path allocates and frees tensors of several MB every chunk: with the defaults about half of
  its time went to page faults (measured: 53 ms per step's sample path, 25 ms with the settings here,
  1 thread). Both thresholds are set, which also fixes them (glibc stops adapting once either is set).
- **The cores are shared out among robustbench processes.** Every process registers itself (a
  ``flock``-held file in a per-user directory, released by the kernel when the process ends however it
  ends); a training (``train``) takes ``cores // live robustbench processes`` threads (at least 1) and checks
  again every second, so two trainings at once run one thread each instead of two threads
  each spinning against the other's (``robustbench bench --contention``: torch's defaults kept 1% of
  one training's throughput for each of two, this 85%). On the SAC and DR-SAC paths the numbers do
  not depend on the thread count (1 and 2 threads gave byte-identical checkpoints, compiled and
  eager). ``OMP_NUM_THREADS`` or ``ROBUSTBENCH_THREADS=N`` set by the user fix the count;
  ``ROBUSTBENCH_THREADS=default`` leaves torch's. ``gen-data`` registers but keeps torch's count:
  its behavior training's numbers do depend on it.
- **Denormal floats are flushed to zero** (FTZ/DAZ). Adam's second moment of gradients below 1e-19
  squares into the denormal range, where every x86 float operation is 10-100x slower: the fused Adam
  step of a 256-wide MLP measured 7x slower on such gradients. The change to any value is below 1e-38.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import tempfile
from pathlib import Path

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
    """Apply the heap and denormal settings to this process; returns which took effect (glibc only
    for the first)."""
    import torch

    libc = _libc()
    heap = bool(libc) and bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return {"malloc_thresholds": heap, "flush_denormal": bool(torch.set_flush_denormal(True))}


_REGISTERED: dict[str, int] = {}  # registry folder -> the pid that registered there (a fork re-registers)
_HELD: list[int] = []  # the registry files' descriptors, held for the process's life


def _registry() -> Path:
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return Path(os.environ.get("ROBUSTBENCH_REGISTRY") or Path(tempfile.gettempdir()) / f"robustbench-{uid}-procs")


def register_process() -> None:
    """Count this process among the robustbench processes using the cores (once per process)."""
    folder = _registry()
    if _REGISTERED.get(str(folder)) == os.getpid():
        return
    import fcntl

    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / f"{os.getpid()}.lock", os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return  # no registry (a read-only temporary directory): torch's threads, as without one
    _REGISTERED[str(folder)] = os.getpid()
    _HELD.append(fd)


def live_processes() -> int:
    """Registered robustbench processes alive now, this one included; stale files are removed."""
    import fcntl

    folder, n = _registry(), 0
    try:
        entries = list(folder.glob("*.lock"))
    except OSError:
        return 1
    for path in entries:
        if path.name == f"{os.getpid()}.lock":
            n += 1
            continue
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            n += 1  # held: its process is alive
        else:
            path.unlink(missing_ok=True)  # its process is gone
        finally:
            os.close(fd)
    return max(1, n)


def fair_threads() -> int | None:
    """The thread count for this process's work: the user's (``OMP_NUM_THREADS``,
    ``ROBUSTBENCH_THREADS``), None for torch's own (``ROBUSTBENCH_THREADS=default``), else its
    share of the cores among the live robustbench processes."""
    fixed = os.environ.get("ROBUSTBENCH_THREADS")
    if fixed == "default":
        return None
    for value in (fixed, os.environ.get("OMP_NUM_THREADS")):
        if value:
            try:
                return max(1, int(value))
            except ValueError:
                pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // live_processes())


_LAST_SHARE = [-1e9]  # when share_cores last looked


def share_cores(min_interval: float = 0.0) -> None:
    """Register this process as a user of the cores, and set torch's thread count to
    :func:`fair_threads` where it differs. A training calls it at its start and at every step with
    ``min_interval=1``: it looks at most once a second (a clock read otherwise)."""
    import time

    import torch

    now = time.monotonic()
    if now - _LAST_SHARE[0] < min_interval:
        return
    _LAST_SHARE[0] = now
    register_process()
    n = fair_threads()
    if n is not None and n != torch.get_num_threads():
        torch.set_num_threads(n)

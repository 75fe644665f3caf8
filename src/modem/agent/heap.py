"""Keep freed memory in the process for the next update (glibc's malloc; issue 48).

An image update on the CPU allocates and frees the same large tensors every time: the float
frames, each convolution's activations (at 224 px, batch 128: 150-200 MB each). By default
glibc returns every block above its mmap threshold (at most 32 MB) to the kernel when it is
freed, so the next update takes a page fault on every 4 KB page again: 4.5 million faults in
three 224 px updates here, a third of their time. :func:`retain_freed_memory` raises the
threshold and stops the heap's trimming, so freed blocks are reused instead (the 224 px update
took 15.3-16.3 s before, 10.4-11.0 s after, one thread; 64 px is unaffected). The cost: the
process keeps its peak heap until it exits instead of returning it in between. Results do not
change. The agent calls it for image models on the CPU.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 1 << 30  # blocks up to 1 GiB come from the heap (larger ones are mapped)
TRIM_THRESHOLD = (1 << 31) - 1  # keep up to 2 GiB free at the heap's top (mallopt takes an int)

_done = False


def retain_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds once per process (True when set; False where the C
    library is not glibc, or not Linux: nothing changes there)."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc
        return False
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None or not hasattr(libc, "gnu_get_libc_version"):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
    return _done

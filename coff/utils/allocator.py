"""Keep freed memory for reuse (glibc): large tensors then cost no fresh page faults.

glibc hands every allocation above its mmap threshold (at most 32 MB) to a fresh ``mmap`` and
returns it on free, so each large temporary of a training step (the (N, N, 256) geometric
embeddings, their gradients) is faulted in page by page again: on the training fixture this was a
third of the CPU step (bench/bench_train_step.py). Serving them from the heap and never trimming it
is what a caching allocator (jemalloc, tcmalloc, PyTorch's CUDA allocator) does; the process keeps
its peak memory instead of giving it back between steps. Numbers are unchanged. The ``coff`` command
does this unless ``COFF_KEEP_FREED_MEMORY=0`` is set (to give memory back, at that speed).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's mallopt parameters (malloc.h)


def keep_freed_memory() -> bool:
    """Tell glibc's malloc to serve large blocks from the heap and keep what is freed; True when it
    applied (Linux with glibc), False elsewhere (nothing changes there) or with
    ``COFF_KEEP_FREED_MEMORY=0`` in the environment."""
    if os.environ.get("COFF_KEEP_FREED_MEMORY", "1").strip() == "0":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1))
    except (OSError, AttributeError):
        return False

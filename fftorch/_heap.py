"""The C heap kept for the temporaries of a CPU solve on the torch path (glibc only).

Eager torch allocates every operation's output afresh: on the torch path that is tens of
``[W, n]`` temporaries of a few MiB per iteration, each freed soon after. glibc's malloc serves a
request above its mmap threshold with a new mapping and unmaps it on free, and gives the top of
its heap back to the OS whenever more than its trim threshold is free there. Its own adjustment
of both (up to the largest block freed so far) lags behind a working set that changes size as
seeds finish, so the next temporaries fault their pages in again, each page zeroed by the kernel:
1.8 to 4 million minor page faults (7 to 16 GB) in one 256-seed L-BFGS run on the rocker
profile's graphs (2.4k and 4.7k free nodes), which ran 1.04 to 1.47 times faster with the heap
kept, by the hour and the kernels (``python scripts/bench_lbfgs.py --section heap`` measures it
per optimiser; the README quotes it).

:func:`kept_heap` wraps every solve (:func:`fftorch.solve`, :func:`fftorch.lbfgs`). On its first
CPU use in a process it sets glibc's ``M_MMAP_THRESHOLD`` to 32 MiB, glibc's cap (larger requests
are mapped whatever the setting), and ``M_TRIM_THRESHOLD`` to 256 MiB, so temporaries up to 32 MiB
reuse the heap's pages; when the outermost solve ends, ``malloc_trim(0)`` gives what is free back
to the OS, so the process keeps no memory it did not keep before. Setting the threshold ends
glibc's own adjustment of it for the rest of the process, which would otherwise have risen
towards the same cap. Nothing is changed off glibc, where the user set glibc's malloc through
the environment (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``, ``MALLOC_TOP_PAD_``,
``GLIBC_TUNABLES``), or with ``FFTORCH_KEEP_HEAP=0``. Results never depend on it (the arithmetic
is the same; torch aligns every block to 64 bytes either way).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from contextlib import contextmanager

__all__ = ["kept_heap", "heap_tuning"]

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 32 * 2**20  # glibc's largest accepted value on 64-bit systems
TRIM_THRESHOLD = 256 * 2**20
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "GLIBC_TUNABLES")

_lock = threading.Lock()
_depth = 0
_libc = None  # glibc's functions once set; False where nothing is changed


def heap_tuning() -> str | None:
    """Why the heap is left as it is (a sentence), or ``None`` where :func:`kept_heap` keeps it."""
    if os.environ.get("FFTORCH_KEEP_HEAP", "1") == "0":
        return "FFTORCH_KEEP_HEAP=0"
    user = [name for name in USER_SETTINGS if name in os.environ]
    if user:
        return f"glibc's malloc is configured by the environment ({', '.join(user)})"
    import platform

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return "not glibc"
    return None


def _glibc():
    global _libc
    if _libc is None:
        _libc = False
        if heap_tuning() is None:
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                if libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) and libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD):
                    _libc = libc
            except (OSError, AttributeError):
                pass
    return _libc


@contextmanager
def kept_heap(device):
    """Keep freed heap memory for reuse during the block on the CPU (module docstring); give it
    back when the outermost block ends. Nested and concurrent blocks share one setting."""
    global _depth
    if getattr(device, "type", device) != "cpu":
        yield
        return
    with _lock:
        libc = _glibc()
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if libc and _depth == 0:
                libc.malloc_trim(0)

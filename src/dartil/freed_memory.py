"""Keep freed memory for reuse: large CPU tensors without a page fault per page per step.

PyTorch's CPU tensors come from ``malloc``. glibc serves every block over 32 MB with a
fresh ``mmap`` and returns it with ``munmap`` when it is freed, so a training step that
makes a few 100 MB activations and gradients (the paper's CNN at 300 x 300: the
convolution's 432,180 outputs for 64 images are 110 MB) faults every one of their pages
in again, zeroed by the kernel, at every step. Measured on these 2 cores
(``benchmarks/bench_cnn.py``): 40% of a training epoch's CPU time was the kernel's, and
telling glibc to keep freed memory in its heap (:func:`keep_freed_memory`: no ``mmap``
for large blocks, no trimming of the heap's top) took the space-to-depth CNN from 195 to
275 frames/s and the plain PyTorch network from 123 to 230. The arithmetic is untouched:
the fits are bit-identical (tested).

The cost: memory a process has freed stays its own (reused by its next allocations, not
returned to the system) until the process ends, so its resident size stays at its peak.
dartil calls :func:`keep_freed_memory` where a torch learner fits or predicts, in the
process that does it; where the processes or Ray backend starts, in the driver that
merges the workers' frames (a 51 MB merge of 20 driving episodes took 15-70 ms,
faulting its pages in, and 8-13 ms with them reused); and in each worker process and
Ray actor as it starts, whose collections make the frames (a call of 20 driving
episodes, 62 MB: 11,000 page faults and 0.70-0.75 s, against 6 and 0.62-0.69 s).
``DARTIL_MALLOPT=0`` in the environment turns it off; it does nothing where the C
library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

__all__ = ["keep_freed_memory"]

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
#: Free memory at the heap's top kept rather than returned: up to 2 GB (mallopt takes an int).
_TRIM_THRESHOLD = 2**31 - 1

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed memory for reuse (once per process).

    Returns whether the setting is in force: False where it is turned off
    (``DARTIL_MALLOPT=0``) or the C library is not glibc.
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def _apply() -> bool:
    if os.environ.get("DARTIL_MALLOPT", "1") == "0":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))

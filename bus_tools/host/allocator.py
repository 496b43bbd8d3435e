"""The C allocator of a campaign's worker: give freed memory back to the OS in large pieces only
(docs/campaign.md, the engine's speed).

Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536``
(``distributed.nanny.pre-spawn-environ``) so that a worker hands the memory of a large task back
to the OS soon after. With that variable set, glibc trims the top of its heap whenever 64 KiB
are free there and stops adapting its thresholds. A closed-loop run allocates and frees small
arrays every tick, so the heap is trimmed over and over and the next allocations fault the pages
in again: a run took 1.3-1.4x as long in such a worker as in a plain process. The local cluster
starts its workers without the variable; a worker of another cluster gets the thresholds that
glibc's own adaptation reaches at most (32 MiB for mmap, twice that for the trim), set at its
first run.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

log = logging.getLogger(__name__)

TRIM_THRESHOLD_ENV = "MALLOC_TRIM_THRESHOLD_"
"""The glibc tunable that Dask's nanny sets for its workers."""
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
"""glibc's largest dynamic mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)."""
TRIM_THRESHOLD_BYTES = 2 * MMAP_THRESHOLD_BYTES
"""glibc's dynamic trim threshold follows twice the mmap threshold."""
_M_TRIM_THRESHOLD = -1  # mallopt parameters, <malloc.h>
_M_MMAP_THRESHOLD = -3

_relaxed = False


def relax_trim_threshold() -> bool:
    """Raise the trim and mmap thresholds of this process if ``MALLOC_TRIM_THRESHOLD_`` set them
    low (module docstring); True when it did (now or at an earlier call). Does nothing where the
    variable is unset or the C library has no ``mallopt`` (not glibc)."""
    global _relaxed
    if _relaxed:
        return True
    if not sys.platform.startswith("linux") or TRIM_THRESHOLD_ENV not in os.environ:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    if mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) != 1 or \
            mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) != 1:
        log.info("mallopt refused the thresholds: %s=%s stays in effect", TRIM_THRESHOLD_ENV,
                 os.environ[TRIM_THRESHOLD_ENV])
        return False
    _relaxed = True
    log.info("%s=%s in the environment: trim threshold raised to %d MiB, mmap threshold to %d "
             "MiB", TRIM_THRESHOLD_ENV, os.environ[TRIM_THRESHOLD_ENV],
             TRIM_THRESHOLD_BYTES >> 20, MMAP_THRESHOLD_BYTES >> 20)
    return True

"""casadi's bundled OpenBLAS on one thread (docs/controller.md, the solver back ends).

casadi's wheel ships its own OpenBLAS (``libcasadi-tp-openblas``) beside numpy's; IPOPT's
linear solver MUMPS calls it. With more than one thread its sums come out in another order,
which changes the last bits of some solves, and near IPOPT's iteration limit whether a plan
converges: the same closed loop then gave other plans in a shell (two threads on two cores)
than in a sweep's worker (one), and ``moose-hil reach`` another trajectory on one core than
on two. The planner's problems are small (a few hundred variables), so one thread costs
nothing measurable and takes none of the 1 kHz loop's cores. Every planner and every search
of ``plant.reachability`` calls ``single_threaded_casadi_blas`` before it solves. Setting
``OPENBLAS_NUM_THREADS`` works only before the library starts; this sets it in place.
"""

from __future__ import annotations

import ctypes
import logging
from pathlib import Path

log = logging.getLogger(__name__)

CASADI_OPENBLAS_GLOB = "libcasadi-tp-openblas.so*"
"""casadi's bundled OpenBLAS, in the casadi package's directory (its Linux wheels)."""


def casadi_openblas() -> ctypes.CDLL | None:
    """casadi's bundled OpenBLAS (loaded, or the one casadi will load), or None where this
    casadi has none."""
    import casadi
    for path in sorted(Path(casadi.__file__).parent.glob(CASADI_OPENBLAS_GLOB)):
        try:
            library = ctypes.CDLL(str(path))
        except OSError as exc:
            log.debug("casadi's OpenBLAS %s cannot be loaded: %s", path, exc)
            continue
        if hasattr(library, "openblas_set_num_threads"):
            return library
    return None


def single_threaded_casadi_blas() -> int | None:
    """Set casadi's OpenBLAS to one thread in this process; returns the thread count it had,
    or None where casadi has no OpenBLAS of its own (nothing to set)."""
    library = casadi_openblas()
    if library is None:
        return None
    before = int(library.openblas_get_num_threads())
    if before != 1:
        library.openblas_set_num_threads(1)
        log.debug("casadi's OpenBLAS: %d threads -> 1", before)
    return before

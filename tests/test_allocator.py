"""A campaign worker's C allocator (bus_tools/host/allocator.py, docs/campaign.md)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bus_tools.host.allocator import MMAP_THRESHOLD_BYTES, TRIM_THRESHOLD_ENV

# allocates and frees 4 MiB with the C allocator, then reports where it came from and what the
# heap kept: the thresholds seen from outside (mallinfo2, glibc >= 2.33)
PROBE = """
import ctypes, sys
from bus_tools.host.allocator import relax_trim_threshold
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = (ctypes.c_void_p,)
relaxed = [relax_trim_threshold(), relax_trim_threshold()]
block = libc.malloc(4 << 20)
mmapped = libc.mallinfo2().hblkhd
libc.free(block)
print(relaxed[0], relaxed[1], mmapped, libc.mallinfo2().keepcost)
"""


def _probe(relax: bool = True, **env_extra) -> tuple[bool, bool, int, int]:
    env = {k: v for k, v in os.environ.items() if k != TRIM_THRESHOLD_ENV}
    code = PROBE if relax else PROBE.replace(
        "relaxed = [relax_trim_threshold(), relax_trim_threshold()]", "relaxed = [False, False]")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**env, **env_extra}, timeout=60)
    if proc.returncode != 0:
        if "mallinfo2" in proc.stderr:
            pytest.skip("the C library has no mallinfo2 (glibc >= 2.33 needed to look inside)")
        raise AssertionError(proc.stderr)
    first, second, mmapped, kept = proc.stdout.split()
    return first == "True", second == "True", int(mmapped), int(kept)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_a_dask_workers_trim_threshold_is_raised_to_glibcs_own_ceiling():
    first, second, mmapped, kept = _probe(**{TRIM_THRESHOLD_ENV: "65536"})
    assert first and second  # raised once, and it says so again
    # 4 MiB is below the raised mmap threshold: from the heap, and kept there after the free
    assert mmapped < 4 << 20 and kept >= 4 << 20
    assert MMAP_THRESHOLD_BYTES > 4 << 20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_a_process_without_the_variable_is_left_alone():
    first, second, mmapped, kept = _probe()
    assert not first and not second
    # glibc's defaults: the first 4 MiB block is mmapped, and given back when freed
    assert mmapped >= 4 << 20 and kept < 1 << 20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_the_nannys_threshold_alone_maps_and_gives_back_each_large_block():
    # what a worker of Dask's nanny has when nothing raises the thresholds
    _, _, mmapped, kept = _probe(relax=False, **{TRIM_THRESHOLD_ENV: "65536"})
    assert mmapped >= 4 << 20 and kept < 1 << 20

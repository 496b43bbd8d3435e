"""CasADi functions compiled to C (the host layer's C compilation; used by the plant's tick and
the ECU's follower).

``compiled_function`` generates the function's C code with CasADi, builds it with the system's
C compiler (``$CC``, else ``gcc`` or ``cc``; ``-O1``, no fast-math: the results are the
interpreted function's) into a shared library cached on disk by the hash of its C code
(``$MOOSE_HIL_CACHE``, default ``~/.cache/moose-hil``, one sub-folder per user of it), and
loads it with ``casadi.external``. ``$MOOSE_HIL_NO_COMPILE=1`` or no compiler: None, and the
caller keeps CasADi's virtual machine (the same results, slower).

``in_place_evaluator`` wraps a function in CasADi's ``FunctionBuffer`` on caller-owned memory:
about 0.2-0.5 us of call overhead instead of tens of microseconds for converting arguments to
DM and back.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

CACHE_ENV = "MOOSE_HIL_CACHE"
NO_COMPILE_ENV = "MOOSE_HIL_NO_COMPILE"


def cache_root() -> Path:
    """Where compiled libraries are kept (``$MOOSE_HIL_CACHE``, default ~/.cache/moose-hil)."""
    return Path(os.environ.get(CACHE_ENV, Path.home() / ".cache" / "moose-hil"))


def compiled_function(fn: ca.Function, cache_folder: str) -> ca.Function | None:
    """``fn`` compiled to a shared library (cached in ``cache_root() / cache_folder`` by the
    hash of its C code), or None when no C compiler works here (the caller keeps the
    interpreted function)."""
    if os.environ.get(NO_COMPILE_ENV) == "1":
        return None
    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        log.info("no C compiler: %s runs on CasADi's virtual machine (slower)", fn.name())
        return None
    generator = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    generator.add(fn)
    source = generator.dump()
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    cache = cache_root() / cache_folder
    library = cache / f"{fn.name()}-{digest}.so"
    try:
        if not library.exists():
            _compile(compiler, fn.name(), source, cache, library)
    except (OSError, RuntimeError) as exc:  # read-only cache, compiler failure
        log.warning("compiling %s failed, keeping the interpreted function: %s", fn.name(), exc)
        return None
    return ca.external(fn.name(), str(library))


def _compile(compiler: str, name: str, source: str, cache: Path, library: Path) -> None:
    """Build the library in a temporary folder of the cache and move it into place."""
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        c_file = Path(tmp) / f"{name}.c"
        c_file.write_text(source)
        built = Path(tmp) / "lib.so"
        log.info("compiling %s (once per machine, cached in %s)", name, cache)
        proc = subprocess.run([compiler, "-O1", "-shared", "-fPIC", "-o", str(built),
                               str(c_file)], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr[-500:])
        os.replace(built, library)  # atomic: a concurrent process sees all or nothing


def in_place_evaluator(fn: ca.Function, arguments, results) -> tuple:
    """``(evaluate, buffer)``: ``evaluate()`` evaluates ``fn`` reading its inputs from
    ``arguments`` and writing its outputs into ``results`` (writable float64 buffers, one per
    input and output: numpy arrays, ``memoryview(bytearray).cast("d")``), in place. The caller
    keeps ``buffer`` alive as long as it calls ``evaluate`` (``evaluate`` holds only its
    address)."""
    buffer, evaluate = fn.buffer()
    for i, memory in enumerate(arguments):
        buffer.set_arg(i, memoryview(memory))
    for i, memory in enumerate(results):
        buffer.set_res(i, memoryview(memory))
    return evaluate, buffer

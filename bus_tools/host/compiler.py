"""Compiling generated C: one driver for the planner's JIT (casadi compiles the NLP's functions
through a shell command) and the code generation of the plant's tick and the ECU's follower (a
shared library cached on disk, ``compiled_function``, evaluated in place on caller-owned memory
through ``in_place_evaluator``).

``$MOOSE_HIL_NO_COMPILE`` (any non-empty value) keeps both interpreted; ``$CC`` names the
compiler (else gcc, else cc); ``$MOOSE_HIL_CACHE`` is where compiled libraries are kept (else
``~/.cache/moose-hil``).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

NO_COMPILE_ENV = "MOOSE_HIL_NO_COMPILE"
CACHE_ENV = "MOOSE_HIL_CACHE"
JIT_FLAGS = ("-O3",)
# casadi writes the generated C file into the current directory: builds take turns in a
# private temporary directory
_JIT_LOCK = threading.Lock()


def compiling_disabled() -> bool:
    """$MOOSE_HIL_NO_COMPILE is set: nothing is compiled."""
    return bool(os.environ.get(NO_COMPILE_ENV))


def c_compiler() -> str | None:
    """The C compiler's path ($CC, else gcc, else cc), None if none is found."""
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def jit_compiler(require_ccache: bool = True) -> str | None:
    """The shell command casadi's JIT compiles with: ``ccache gcc`` (or $CC), None if missing
    or $MOOSE_HIL_NO_COMPILE is set."""
    if compiling_disabled():
        return None
    compiler = c_compiler()
    ccache = shutil.which("ccache")
    if compiler is None or (require_ccache and ccache is None):
        return None
    return f"{ccache} {compiler}" if ccache else compiler


@contextlib.contextmanager
def jit_directory():
    """A private temporary directory as the current one while casadi generates and compiles.

    casadi 3.7 has no option for where its JIT writes the generated C (it uses the current
    directory), so this changes the *process's* working directory for the build (under 1 s
    from ccache). The nodes build their planners before they open recordings or logs; a
    library user who builds a planner while another thread works with relative paths should
    build it first."""
    with _JIT_LOCK, tempfile.TemporaryDirectory(prefix="moose-hil-jit-") as directory:
        previous = os.getcwd()
        os.chdir(directory)
        try:
            yield directory
        finally:
            os.chdir(previous)


def cache_directory(kind: str) -> Path:
    """Where compiled libraries of ``kind`` are kept ($MOOSE_HIL_CACHE/KIND)."""
    return Path(os.environ.get(CACHE_ENV, Path.home() / ".cache" / "moose-hil")) / kind


def compiled_function(fn: ca.Function, kind: str = "plant") -> ca.Function | None:
    """``fn`` compiled to a shared library (cached by the hash of its C code under
    ``cache_directory(kind)``), or None when no C compiler works here (the caller keeps the
    interpreted function)."""
    if compiling_disabled():
        return None
    compiler = c_compiler()
    if compiler is None:
        log.info("no C compiler: the %s runs on CasADi's virtual machine (slower)", kind)
        return None
    generator = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    generator.add(fn)
    source = generator.dump()
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    cache = cache_directory(kind)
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
    input and output: numpy arrays, ``memoryview(bytearray).cast("d")``), in place: about
    0.2-0.5 us of call overhead instead of tens of microseconds for converting arguments to DM
    and back. The caller keeps ``buffer`` alive as long as it calls ``evaluate`` (``evaluate``
    holds only its address)."""
    buffer, evaluate = fn.buffer()
    for i, memory in enumerate(arguments):
        buffer.set_arg(i, memoryview(memory))
    for i, memory in enumerate(results):
        buffer.set_res(i, memoryview(memory))
    return evaluate, buffer

"""A cache of compiled C libraries, keyed on their source: each one is compiled once per machine.

The NMPC's solvers (:mod:`towkite.nmpc.tree_ip`, :mod:`towkite.nmpc.fatrop`) and the plant step and EKF transition
of the lockstep runs (:func:`compiled_function`, used by :mod:`towkite.sim.lockstep`) are such libraries.

A library lives in ``<root>/<key>/lib.so`` next to its source ``lib.c``, where the key is the SHA-256 of the
source, the compiler's name and the flags (:func:`library_key`), so any change of the generated code compiles a new
library and an unchanged one is reused by every process. The library is written to a temporary name and renamed
atomically, so concurrent jobs never load a partial file.

Root: ``$TOWKITE_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/towkite`` or ``~/.cache/towkite`` (:func:`cache_dir`).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import casadi as ca

#: Number of libraries compiled by this process (tests check that a second construction reuses the cache).
COMPILE_COUNT = 0


def cache_dir() -> Path:
    """Root of the compiled-library cache (``$TOWKITE_CACHE_DIR``, else the user cache folder)."""
    env = os.environ.get("TOWKITE_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "towkite"


def compiler() -> str | None:
    """The C compiler used (``$CC``, else gcc, else cc), or None if none is installed."""
    for cand in (os.environ.get("CC"), "gcc", "cc"):
        if cand and shutil.which(cand):
            return cand
    return None


@dataclass(frozen=True)
class CompiledLibrary:
    """A compiled shared library of the cache.

    Attributes
    ----------
    path : pathlib.Path
        The shared library.
    key : str
        The cache key (:func:`library_key`).
    compiled : bool
        Whether this call compiled it (False: loaded from the cache).
    codegen_s, compile_s : float
        Wall time of code generation and of the compiler [s] (``compile_s`` is 0 when loaded from the cache).
    source_bytes : int
        Size of the C source [bytes].
    """

    path: Path
    key: str
    compiled: bool
    codegen_s: float
    compile_s: float
    source_bytes: int

    def function(self, name: str) -> ca.Function:
        """Load the CasADi function ``name`` of the library."""
        return ca.external(name, str(self.path))


def library_key(source: str, cc: str | None, flags: tuple[str, ...]) -> str:
    """Cache key: SHA-256 of the C source, the compiler's name (None: no compiler) and the flags."""
    h = hashlib.sha256(source.encode())
    h.update(("\0" + os.path.basename(cc or "") + "\0" + " ".join(flags)).encode())
    return h.hexdigest()


def compile_library(source: str, flags: tuple[str, ...], root: Path | None = None) -> CompiledLibrary:
    """Compile ``source`` with ``flags`` into ``<root>/<key>/lib.so``, or reuse the cached library.

    ``root`` None is :func:`cache_dir`.

    Raises
    ------
    RuntimeError
        If no C compiler is installed or the compiler fails (with its message).
    """
    global COMPILE_COUNT
    cc = compiler()
    key = library_key(source, cc, flags)
    folder = (root or cache_dir()) / key
    lib = folder / "lib.so"
    if lib.is_file():
        return CompiledLibrary(lib, key, False, 0.0, 0.0, len(source))
    if cc is None:
        raise RuntimeError("no C compiler (gcc/cc, or $CC) found to build a compiled library (the NMPC's solver, the "
                           "lockstep plant and EKF); install gcc, or set $CC")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp_c = tempfile.mkstemp(suffix=".c", prefix=".lib-", dir=folder)
    with os.fdopen(fd, "w") as fh:
        fh.write(source)
    tmp_so = tmp_c[:-2] + ".so"
    start = time.perf_counter()
    try:
        proc = subprocess.run([cc, *flags, tmp_c, "-o", tmp_so, "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the library {folder / 'lib.c'} failed ({cc}): {proc.stderr[-2000:]}")
        os.replace(tmp_c, folder / "lib.c")
        os.replace(tmp_so, lib)  # atomic: a concurrent loader sees no partial library
    finally:
        for leftover in (tmp_c, tmp_so):
            if os.path.exists(leftover):
                os.remove(leftover)
    COMPILE_COUNT += 1
    return CompiledLibrary(lib, key, True, 0.0, time.perf_counter() - start, len(source))


def generated_library(generate: Callable[[], str], flags: tuple[str, ...], root: Path | None = None) -> CompiledLibrary:
    """:func:`compile_library` of the source ``generate()`` returns; ``codegen_s`` is the wall time of ``generate``."""
    start = time.perf_counter()
    source = generate()
    codegen_s = time.perf_counter() - start
    return replace(compile_library(source, flags, root), codegen_s=codegen_s)


#: Flags of :func:`compiled_function`'s libraries: no contraction into fused multiply-adds and no reordering, so the
#: compiled function performs the SX instructions CasADi's virtual machine performs, one IEEE operation each.
VM_EQUAL_CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-math-errno", "-ffp-contract=off")


def compiled_function(function: ca.Function, root: Path | None = None) -> ca.Function:
    """``function`` generated as C, compiled into the cache and loaded: the same numbers, several times faster.

    Each SX instruction becomes one C operation and the library is compiled with :data:`VM_EQUAL_CFLAGS`, so the
    results equal those of CasADi's SX virtual machine to the bit (``sin``, ``cos`` and the others are the same
    libm calls); ``tests/test_lockstep.py`` checks it on the plant step and the EKF transition.

    Parameters
    ----------
    function : casadi.Function
        An SX function.
    root : pathlib.Path, optional
        Cache root (default :func:`cache_dir`).

    Raises
    ------
    RuntimeError
        If no C compiler is installed or it fails (:func:`compile_library`).
    """
    def generate() -> str:
        cg = ca.CodeGenerator("lib.c", {"with_header": False})
        cg.add(function)
        return cg.dump()

    return generated_library(generate, VM_EQUAL_CFLAGS, root).function(function.name())

"""A cache of compiled C libraries, keyed on their source: each one is compiled once per machine.

The NMPC's solvers (:mod:`towkite.nmpc.tree_ip`, :mod:`towkite.nmpc.fatrop`) and the plant step and EKF transition
of the lockstep runs (:func:`compiled_function`, used by :mod:`towkite.sim.lockstep`) are such libraries.

A library lives in ``<root>/<key>/lib.so`` next to its source: one file ``lib.c``, or the files of a library built
from several units and headers (the tree_ip solver's). The key is the SHA-256 of the sources and their names, the
compiler's name and the flags (:func:`library_key`), so any change of the generated code compiles a new library and
an unchanged one is reused by every process. The library is written to a temporary name and renamed atomically, so
concurrent jobs never load a partial file.

Root: ``$TOWKITE_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/towkite`` or ``~/.cache/towkite`` (:func:`cache_dir`).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Mapping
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
        Size of the C sources [bytes].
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


#: A library's sources: one C source, or file names (``*.c`` units, compiled; headers, included) and their texts.
Sources = str | Mapping[str, str]


def _files(sources: Sources) -> dict[str, str]:
    """The file names and texts of ``sources`` (one source: ``lib.c``)."""
    if isinstance(sources, str):
        return {"lib.c": sources}
    if not any(name.endswith(".c") for name in sources) or any(os.sep in name or name.startswith(".")
                                                                  for name in sources):
        raise ValueError(f"a library's sources need a *.c unit and plain file names, got {sorted(sources)}")
    return dict(sources)


def library_key(sources: Sources, cc: str | None, flags: tuple[str, ...]) -> str:
    """Cache key: SHA-256 of the C sources (one source: its text; several: their names and texts), the compiler's
    name (None: no compiler) and the flags."""
    if isinstance(sources, str):
        h = hashlib.sha256(sources.encode())
    else:
        h = hashlib.sha256()
        for name in sorted(sources):
            h.update(f"\0{name}\0{len(sources[name])}\0".encode() + sources[name].encode())
    h.update(("\0" + os.path.basename(cc or "") + "\0" + " ".join(flags)).encode())
    return h.hexdigest()


def compile_library(sources: Sources, flags: tuple[str, ...], root: Path | None = None) -> CompiledLibrary:
    """Compile ``sources`` with ``flags`` into ``<root>/<key>/lib.so``, or reuse the cached library.

    ``sources`` is one C source, or a mapping of file names to texts: every ``*.c`` is compiled (with the folder of
    the headers on the include path) and linked into the library. ``root`` None is :func:`cache_dir`.

    Raises
    ------
    RuntimeError
        If no C compiler is installed or the compiler fails (with its message).
    ValueError
        If a mapping has no ``*.c`` unit, or a name that is not a plain file name.
    """
    global COMPILE_COUNT
    files = _files(sources)
    size = sum(len(text) for text in files.values())
    cc = compiler()
    key = library_key(sources, cc, flags)
    folder = (root or cache_dir()) / key
    lib = folder / "lib.so"
    if lib.is_file():
        return CompiledLibrary(lib, key, False, 0.0, 0.0, size)
    if cc is None:
        raise RuntimeError("no C compiler (gcc/cc, or $CC) found to build a compiled library (the NMPC's solver, the "
                           "lockstep plant and EKF); install gcc, or set $CC")
    folder.mkdir(parents=True, exist_ok=True)
    build = Path(tempfile.mkdtemp(prefix=".build-", dir=folder))
    start = time.perf_counter()
    try:
        for name, text in files.items():
            (build / name).write_text(text)
        units = [str(build / name) for name in files if name.endswith(".c")]
        proc = subprocess.run([cc, *flags, "-I", str(build), *units, "-o", str(build / "lib.so"), "-lm"],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the library {folder} ({', '.join(files)}) failed ({cc}): "
                               f"{proc.stderr[-2000:]}")
        for name in files:
            os.replace(build / name, folder / name)
        os.replace(build / "lib.so", lib)  # atomic, and last: a concurrent loader sees no partial library
    finally:
        shutil.rmtree(build, ignore_errors=True)
    COMPILE_COUNT += 1
    return CompiledLibrary(lib, key, True, 0.0, time.perf_counter() - start, size)


def generated_library(generate: Callable[[], Sources], flags: tuple[str, ...],
                      root: Path | None = None) -> CompiledLibrary:
    """:func:`compile_library` of the sources ``generate()`` returns; ``codegen_s`` is the wall time of ``generate``."""
    start = time.perf_counter()
    source = generate()
    codegen_s = time.perf_counter() - start
    return replace(compile_library(source, flags, root), codegen_s=codegen_s)


#: Flags of :func:`compiled_function`'s libraries: no contraction into fused multiply-adds and no reordering, so the
#: compiled function performs the SX instructions CasADi's virtual machine performs, one IEEE operation each.
VM_EQUAL_CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-math-errno", "-ffp-contract=off")


def compiled_function_library(function: ca.Function, root: Path | None = None) -> CompiledLibrary:
    """The library :func:`compiled_function` loads ``function`` from: CasADi's C of it (its symbol is the function's
    name, with CasADi's calling convention), compiled with :data:`VM_EQUAL_CFLAGS` into the cache.

    Raises
    ------
    RuntimeError
        If no C compiler is installed or it fails (:func:`compile_library`).
    """
    def generate() -> str:
        cg = ca.CodeGenerator("lib.c", {"with_header": False})
        cg.add(function)
        return cg.dump()

    return generated_library(generate, VM_EQUAL_CFLAGS, root)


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
    return compiled_function_library(function, root).function(function.name())

"""The libraries' processor dispatch, pinned to paths every x86-64-v2 processor takes.

torch, MKL, numpy and glibc's libm each pick a code path by the processor they run on (AVX-512, AVX2 and FMA
paths where the processor has them), and those paths round differently: the same commit trained other networks
and flew other campaigns on other processors (docs/measurements.md, "2026-12-25 The same bits on every
processor"). :func:`pin_environment` sets, for every job the pipeline starts, the switch each library reads at
its start:

- torch ``ATEN_CPU_CAPABILITY=default`` (its kernels compiled for the x86-64 baseline, not the AVX2 or AVX-512
  ones);
- MKL ``MKL_CBWR=COMPATIBLE`` (its SSE2 branch, the one MKL keeps equal on every Intel and compatible processor);
- numpy ``NPY_DISABLE_CPU_FEATURES`` of its dispatch targets above the baseline (X86_V3, X86_V4, AVX512_ICL,
  AVX512_SPR): numpy's baseline build, which calls libm for the functions it would otherwise evaluate in SIMD;
- glibc ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX,-AVX2,-FMA,...``: libm's SSE2 variants of sin, cos, tan, exp, log,
  pow, atan, expm1..., not the FMA ones its ifuncs pick otherwise.

A switch is a mask: it turns a feature off, never on, so on a processor without the feature it changes nothing
and every processor runs the same path. That covers AVX-512 too: each pin lies below AVX2, and AVX-512 paths are
only ever chosen above it. The values the user's shell gives are not trusted: torch's is replaced, MKL's unless
it is COMPATIBLE already, and numpy's and glibc's masks are extended by the project's (a user may mask more,
never less).

Not covered by a switch here: OpenBLAS (numpy's matmul and linalg), whose kernel this machine fixes with
``OPENBLAS_CORETYPE``, and GCC's ``target_clones`` in the NMPC's lanes (:mod:`towkite.nmpc.lanes`), whose clones
give the same bits by construction (checked). :func:`dispatch_facts` reports what a process runs, for the report's
provenance.
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Mapping, MutableMapping
from pathlib import Path
from typing import Any

#: torch's kernel set: the x86-64 baseline build of its vectorised kernels.
TORCH_CAPABILITY = "default"
#: MKL's conditional-numerical-reproducibility branch: its SSE2 code, equal on every x86-64 processor.
MKL_BRANCH = "COMPATIBLE"
#: numpy's dispatch targets above its X86_V2 baseline (numpy 2.4's names), all turned off.
NUMPY_DISABLED = ("X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR")
#: glibc's names (2.36: no ``_Usable`` suffix) of the x86-64-v3 and v4 features, masked for its ifuncs.
GLIBC_MASKED = ("AVX", "AVX2", "FMA", "FMA4", "F16C", "BMI1", "BMI2", "LZCNT", "MOVBE", "AVX_VNNI",
                "AVX512F", "AVX512CD", "AVX512BW", "AVX512DQ", "AVX512VL")
#: The glibc tunable that masks hardware capabilities.
GLIBC_HWCAPS = "glibc.cpu.hwcaps"


def _tokens(value: str | None, sep: str) -> list[str]:
    """The non-empty, stripped items of ``value`` split at ``sep`` (blanks too for numpy's lists)."""
    if not value:
        return []
    text = value.replace(" ", sep) if sep == "," else value
    return [t.strip() for t in text.split(sep) if t.strip()]


def _union(first: list[str], extra: tuple[str, ...] | list[str]) -> list[str]:
    """``first`` followed by the items of ``extra`` it lacks, in order."""
    return first + [t for t in extra if t not in first]


def glibc_tunables(current: str | None) -> str:
    """``GLIBC_TUNABLES`` with :data:`GLIBC_MASKED` masked, the other tunables and masks of ``current`` kept."""
    entries, hwcaps = [], []
    for entry in _tokens(current, ":"):
        name, _, value = entry.partition("=")
        if name == GLIBC_HWCAPS:
            hwcaps = _union(hwcaps, _tokens(value, ","))
        else:
            entries.append(entry)
    hwcaps = _union(hwcaps, [f"-{name}" for name in GLIBC_MASKED])
    return ":".join([*entries, f"{GLIBC_HWCAPS}={','.join(hwcaps)}"])


def pinned_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """The variables to set so that a process started with ``environ`` runs the pinned paths.

    Parameters
    ----------
    environ : mapping
        The environment the job would get (the user's shell).

    Returns
    -------
    dict
        ``ATEN_CPU_CAPABILITY``, ``MKL_CBWR``, ``NPY_DISABLE_CPU_FEATURES`` and ``GLIBC_TUNABLES``; numpy's and
        glibc's lists keep whatever ``environ`` masks already.
    """
    return {
        "ATEN_CPU_CAPABILITY": TORCH_CAPABILITY,
        "MKL_CBWR": environ["MKL_CBWR"] if _covers("MKL_CBWR", environ.get("MKL_CBWR")) else MKL_BRANCH,
        "NPY_DISABLE_CPU_FEATURES": " ".join(_union(_tokens(environ.get("NPY_DISABLE_CPU_FEATURES"), ","),
                                                    NUMPY_DISABLED)),
        "GLIBC_TUNABLES": glibc_tunables(environ.get("GLIBC_TUNABLES")),
    }


def pin_environment(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set :func:`pinned_environment` in ``environ`` (``os.environ``) for the processes started after it.

    Each library reads its switch once, when it loads, so this pins the processes started afterwards (the
    Snakefile's jobs), not the running one. ``NPY_ENABLE_CPU_FEATURES``, which would override numpy's mask, is
    removed. Returns the variables set.
    """
    environ = os.environ if environ is None else environ
    pinned = pinned_environment(environ)
    environ.update(pinned)
    environ.pop("NPY_ENABLE_CPU_FEATURES", None)
    return pinned


def start_environment() -> dict[str, str]:
    """The environment this process started with (``/proc/self/environ``; ``os.environ`` where it is absent).

    The libraries read their switches from it at start-up, so a later change of ``os.environ`` tells nothing.
    """
    try:
        raw = Path("/proc/self/environ").read_bytes()
    except OSError:
        return dict(os.environ)
    pairs = (item.split(b"=", 1) for item in raw.split(b"\0") if b"=" in item)
    return {k.decode(errors="replace"): v.decode(errors="replace") for k, v in pairs}


def _mkl_branch() -> int | str:
    """MKL's CNR branch (3 is COMPATIBLE, 2 AUTO, 1 off) in torch's bundled MKL, or why it cannot be read."""
    try:
        import torch

        lib = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
        get = lib.mkl_serv_cbwr_get
    except (ImportError, OSError, AttributeError) as exc:
        return f"unknown ({type(exc).__name__})"
    get.restype, get.argtypes = ctypes.c_int, [ctypes.c_int]
    return int(get(1))


def unpinned(torch_loaded: bool | None = None) -> list[str]:
    """What in this process does not run the pinned paths (empty when everything does).

    Parameters
    ----------
    torch_loaded : bool, optional
        Check torch's capability (default: when torch is imported already).
    """
    start = start_environment()
    problems = []
    want = pinned_environment(start)
    for name in ("MKL_CBWR", "NPY_DISABLE_CPU_FEATURES", "GLIBC_TUNABLES"):
        if start.get(name) != want[name] and not _covers(name, start.get(name)):
            problems.append(f"{name}={start.get(name)!r} at start-up (wanted {want[name]!r})")
    if "NPY_ENABLE_CPU_FEATURES" in start:
        problems.append(f"NPY_ENABLE_CPU_FEATURES={start['NPY_ENABLE_CPU_FEATURES']!r} overrides numpy's mask")
    if torch_loaded if torch_loaded is not None else "torch" in sys.modules:
        import torch

        capability = torch.backends.cpu.get_cpu_capability()
        if capability.lower() != TORCH_CAPABILITY:
            problems.append(f"torch runs its {capability} kernels (wanted {TORCH_CAPABILITY})")
    return problems


def _covers(name: str, value: str | None) -> bool:
    """Whether ``value`` of ``name`` masks at least what the pin masks (a user may mask more)."""
    if value is None:
        return False
    if name == "MKL_CBWR":  # COMPATIBLE, or COMPATIBLE,STRICT
        return _tokens(value, ",")[:1] == [MKL_BRANCH]
    if name == "NPY_DISABLE_CPU_FEATURES":
        return set(NUMPY_DISABLED) <= set(_tokens(value, ","))
    if name == "GLIBC_TUNABLES":
        masks = [m for e in _tokens(value, ":") if e.startswith(GLIBC_HWCAPS + "=")
                 for m in _tokens(e.partition("=")[2], ",")]
        return {f"-{n}" for n in GLIBC_MASKED} <= set(masks)
    return False


def require_pinned(what: str) -> None:
    """Raise RuntimeError naming what is not pinned in this process, and how to run ``what`` pinned."""
    problems = unpinned()
    if problems:
        raise RuntimeError(
            f"{what} needs the pinned processor paths, and this process has: {'; '.join(problems)}. Run it through "
            "the Snakefile (which sets them for every job), or start Python with the variables of "
            "towkite.pinning.pinned_environment(os.environ) set, e.g. ATEN_CPU_CAPABILITY=default MKL_CBWR=COMPATIBLE")


def dispatch_facts() -> dict[str, Any]:
    """The paths this process runs: torch's capability, MKL's branch, numpy's and glibc's masks, numpy's targets."""
    start = start_environment()
    facts: dict[str, Any] = {"ATEN_CPU_CAPABILITY": start.get("ATEN_CPU_CAPABILITY"),
                             "MKL_CBWR": start.get("MKL_CBWR"),
                             "NPY_DISABLE_CPU_FEATURES": start.get("NPY_DISABLE_CPU_FEATURES"),
                             "GLIBC_TUNABLES": start.get("GLIBC_TUNABLES"),
                             "OPENBLAS_CORETYPE": start.get("OPENBLAS_CORETYPE")}
    try:
        import torch

        facts["torch_capability"] = torch.backends.cpu.get_cpu_capability()
    except ImportError:
        facts["torch_capability"] = "not installed"
    facts["mkl_cbwr_branch"] = _mkl_branch()
    try:
        from numpy._core import _multiarray_umath as umath

        facts["numpy_dispatch"] = [t for t in umath.__cpu_dispatch__ if umath.__cpu_features__.get(t)]
    except (ImportError, AttributeError):
        facts["numpy_dispatch"] = "unknown"
    facts["pinned"] = not unpinned(torch_loaded="torch" in sys.modules)
    return facts

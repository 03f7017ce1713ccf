"""Building the firmware: the cross build (make + arm-none-eabi-gcc), its footprint, and a host build for tests.

``build_firmware`` calls the firmware's ``Makefile``; ``firmware_size`` reads ``arm-none-eabi-size -A``;
``footprint`` builds both images of a network and measures them, with the stack high-water mark of a short
run on target (rule ``firmware``); ``build_host_library`` compiles the same EKF/network C with the host's gcc
into a shared library that :class:`HostFirmware` drives through ctypes (the numerical tests use it).

The firmware sources (``src/``, ``Makefile``, ``linker.ld``) are not part of the package: every function that
compiles them takes their directory, ``source_dir``, as an argument (the workflow's ``FIRMWARE_SRC``).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from towkite import paper
from towkite.embedded.protocol import STATE_DIM
from towkite.embedded.qemu import LINKS, ToolMissing, require_tool
from towkite.embedded.session import HilFeedback, HilSession, HilSettings
from towkite.embedded.targets import meets_targets

__all__ = ["build_firmware", "image_sha256", "firmware_size", "stack_high_water", "footprint", "semihost_images",
           "build_host_library", "HostFirmware", "prepare_sources", "FirmwareBuildError", "ToolMissing", "HOST_SOURCES",
           "FOOTPRINT_TARGET_BYTES", "SIZE_FIGURES", "STACK_CHECK_X0", "STACK_RESERVE_MIN", "TWIN_TICKS_TOLERANCE"]

#: The firmware's C sources compiled into the host library (with the generated ``ekf_model.c``).
HOST_SOURCES = ("ekf.c", "nn_f32.c", "nn_q15.c", "controller.c", "node.c", "fastmath.c", "crc16.c")
#: The host build's flags (:func:`build_host_library`) but the network's selection, includes and files.
HOST_CFLAGS = ("-shared", "-fPIC", "-O2", "-std=c11", "-ffp-contract=off", "-fno-fast-math",
               "-fsingle-precision-constant", "-Wdouble-promotion", "-Werror=double-promotion", "-DHOST_BUILD")
#: Footprint target (≤ 16 kB) in bytes. Convention: 1 kB = 1000 B, as in the report and the paper's 51.32 kB
#: (``paper_total_bytes`` = :data:`towkite.paper.FOOTPRINT_BYTES`).
FOOTPRINT_TARGET_BYTES = 16_000
#: The figures of ``size.json`` (and of its ``q15`` part) its readers rely on [B], each a finite number ≥ 0
#: (:mod:`towkite.embedded.summary`).
SIZE_FIGURES = ("text", "data", "bss", "stack_reserve", "flash_bytes", "ram_static_bytes", "total_bytes",
                "stack_high_water")
#: Smallest stack reserve [B] (``firmware.stack_reserve``; the schema's bound): firmware/linker.ld asserts it.
STACK_RESERVE_MIN = 1024
#: Start of the stack check's run: θ, φ, ψ [rad]; E0 and v0 come from the config's ``ekf`` initial values.
STACK_CHECK_X0 = (0.6, 0.0, 0.0)
#: How far [SysTick ticks] a semihosting image's EKF and network counts may lie from its UART twin's: none. The
#: firmware restarts SysTick once a frame is decoded (``systick_restart``), so a count no longer carries the
#: counter's phase after the core's sleep (under QEMU the host's time) and the same code counts the same ticks.
TWIN_TICKS_TOLERANCE = 0

_log = logging.getLogger(__name__)


class FirmwareBuildError(RuntimeError):
    """``make`` failed; the message carries its output."""


def build_firmware(source_dir: Path | str, gen_dir: Path | str, build_dir: Path | str, *, nn: str,
                   stack_reserve: int, extra_cflags: str = "", target: str | None = None, jobs: int = 1,
                   link: str = "uart") -> Path:
    """Build the firmware ELF.

    Parameters
    ----------
    source_dir : path
        The firmware's source directory (``Makefile``, ``linker.ld``, ``src/``).
    gen_dir : path
        Directory of the generated sources (:func:`towkite.embedded.codegen.generate`).
    build_dir : path
        Build directory, outside ``source_dir``; the ELF is ``<build_dir>/<target>.elf``.
    nn : {"float", "q15"}
        Network build: float32 or Q15 fixed point.
    stack_reserve : int
        Stack reserve [bytes] the linker sets aside (and checks against the 96 kB RAM); config
        ``firmware.stack_reserve``.
    extra_cflags : str
        Extra compiler flags (tests use ``-DBIG_STATIC_BUFFER=...``). They are code, which make expands: no place
        for a path.
    target : str, optional
        ELF name without suffix (default ``firmware`` or ``firmware_q``, with ``_semihost`` on that link).
    jobs : int
        Parallel make jobs.
    link : {"uart", "semihost"}
        The serial link (:data:`towkite.embedded.qemu.LINKS`): UART0, what a chip runs, or semihosting pipes, for
        the emulator only (the same frames at a fraction of QEMU's CPU; see :mod:`towkite.embedded.qemu`).

    Returns
    -------
    pathlib.Path
        The ELF.

    Raises
    ------
    ToolMissing
        If the cross compiler or make is not installed.
    FileNotFoundError
        If ``source_dir`` has no ``Makefile``.
    FirmwareBuildError
        If make fails (for instance a region overflow at link time), or ``build_dir`` lies in ``source_dir``.

    Notes
    -----
    The three directories may lie at any path (blanks, ``$``, quotes, parentheses): make runs in a temporary
    directory where ``firmware``, ``gen`` and ``build`` link to them, and sees these names only (:func:`_stage`).
    The image is the same at every path: the debug information records the sources as ``firmware/src/*.c`` and
    ``gen/ekf_model.c`` relative to ``.`` (the Makefile's ``-ffile-prefix-map``), and code and data never held a
    path, so :func:`image_sha256` identifies the image wherever it was built.
    """
    if nn not in ("float", "q15"):
        raise ValueError(f"nn must be 'float' or 'q15', got {nn!r}")
    if link not in LINKS:
        raise ValueError(f"link must be one of {LINKS}, got {link!r}")
    if int(stack_reserve) < STACK_RESERVE_MIN:
        raise ValueError(f"firmware.stack_reserve = {stack_reserve!r} must be >= {STACK_RESERVE_MIN} [B] (the linker "
                         f"script's assertion); set at least {STACK_RESERVE_MIN}")
    source_dir = _source_dir(source_dir)
    require_tool("arm-none-eabi-gcc")
    make = require_tool("make")
    gen_dir = Path(gen_dir).resolve()
    build_dir = Path(build_dir).resolve()
    if build_dir == source_dir or source_dir in build_dir.parents:
        raise FirmwareBuildError(f"BUILD_DIR must lie outside the source tree {source_dir}, got {build_dir}: give a "
                                 "build directory outside firmware/")
    target = target or ("firmware" if nn == "float" else "firmware_q") + ("_semihost" if link == "semihost" else "")
    if not _MAKE_SAFE.fullmatch(target):
        raise ValueError(f"target must be a file name of [A-Za-z0-9._+-], got {target!r}")
    build_dir.mkdir(parents=True, exist_ok=True)
    # make and the compiler see the fixed relative names of the stage only (see the module's _stage).
    with _stage(source_dir, gen_dir, build_dir) as stage:
        cmd = [make, "-f", "firmware/Makefile", f"-j{int(jobs)}", "GEN_DIR=gen", "BUILD_DIR=build", f"NN={nn}",
               f"STACK_RESERVE={int(stack_reserve)}", f"TARGET={target}", f"EXTRA_CFLAGS={extra_cflags}",
               f"LINK={link}"]
        proc = subprocess.run(cmd, cwd=stage, env={**os.environ, "PWD": str(stage)}, capture_output=True,
                              text=True)
    if proc.returncode != 0:
        raise FirmwareBuildError(f"firmware build failed ({' '.join(cmd)} in a directory where firmware -> "
                                 f"{source_dir}, gen -> {gen_dir}, build -> {build_dir}):\n{proc.stdout[-3000:]}\n"
                                 f"{proc.stderr[-3000:]}")
    return build_dir / f"{target}.elf"


#: The characters the firmware Makefile accepts in a path (its PATH_CHARS).
_MAKE_SAFE = re.compile(r"[A-Za-z0-9/._+-]+")


@contextlib.contextmanager
def _stage(source_dir: Path, gen_dir: Path, build_dir: Path) -> Iterator[Path]:
    """A new directory where ``firmware``, ``gen`` and ``build`` link to the three directories, removed afterwards.

    make expands ``$`` in the paths it is given, splits them at blanks and hands its recipes to a shell, so the
    real paths (a checkout under ``/tmp/x y_$(touch p)/``, say) never reach it: it runs in this directory with
    the relative names only. Its own path comes from :func:`tempfile.mkdtemp` and must be of the Makefile's
    characters; the debug information maps it to ``.``, so the image does not depend on it either.

    Raises
    ------
    FirmwareBuildError
        If the temporary directory's path (``TMPDIR``) holds characters make cannot carry.
    """
    stage = Path(tempfile.mkdtemp(prefix="towkite-fw-")).resolve()
    try:
        if not _MAKE_SAFE.fullmatch(str(stage)):
            raise FirmwareBuildError(f"the temporary directory {stage} holds characters make cannot carry as a path "
                                     f"(anything but [A-Za-z0-9/._+-]): set TMPDIR to a directory without them")
        for name, real in (("firmware", source_dir), ("gen", gen_dir), ("build", build_dir)):
            (stage / name).symlink_to(real, target_is_directory=True)
        yield stage
    finally:
        shutil.rmtree(stage, ignore_errors=True)  # the links only: rmtree does not follow them


def image_sha256(elf: Path | str) -> str:
    """SHA-256 of a firmware image, the whole file: what ``sha256sum firmware.elf`` prints.

    The digest identifies the image a HIL result was flown with (the certificate ledger records it). It depends on
    the image's sources, the generated C, the flags and the toolchain only, not on where the checkout lies: the
    build maps every source path to a fixed relative one (``-ffile-prefix-map``, see :func:`build_firmware`), so
    the debug sections carry no absolute path. The loadable sections are the same bytes at any path.

    Parameters
    ----------
    elf : path
        The ELF (``firmware.elf``, ``firmware_q.elf``, ``firmware_semihost.elf``, ...).

    Returns
    -------
    str
        64 lowercase hexadecimal digits.

    Raises
    ------
    FileNotFoundError
        If ``elf`` does not exist (build it with the ``firmware`` rule).
    """
    path = Path(elf)
    if not path.is_file():
        raise FileNotFoundError(f"firmware image {path} does not exist (build it with the 'firmware' rule)")
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            digest.update(block)
    return digest.hexdigest()


def _source_dir(source_dir: Path | str) -> Path:
    """``source_dir`` resolved, or FileNotFoundError if it is not the firmware's source directory."""
    path = Path(source_dir).resolve()
    if not (path / "Makefile").is_file() or not (path / "src").is_dir():
        raise FileNotFoundError(f"{path} is not the firmware source directory (it needs Makefile and src/; the "
                                f"workflow passes FIRMWARE_SRC of workflow/rules/common.smk)")
    return path


def firmware_size(elf: Path | str) -> dict[str, int]:
    """Footprint from ``arm-none-eabi-size -A``.

    Returns
    -------
    dict
        ``text`` (vector table, code, constants), ``data`` (initialized RAM, also stored in flash),
        ``bss`` (zeroed RAM, without the stack), ``stack_reserve``, ``flash_bytes`` = text + data,
        ``ram_static_bytes`` = data + bss, ``total_bytes`` = flash_bytes + ram_static_bytes.
    """
    size = require_tool("arm-none-eabi-size")
    out = subprocess.run([size, "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    sections: dict[str, int] = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0].startswith(".") and parts[1].isdigit():
            sections[parts[0]] = int(parts[1])
    text = sum(sections.get(s, 0) for s in (".isr_vector", ".text", ".ARM.exidx"))
    data = sections.get(".data", 0)
    bss = sections.get(".bss", 0)
    flash = text + data
    ram = data + bss
    return {"text": text, "data": data, "bss": bss, "stack_reserve": sections.get(".stack", 0),
            "flash_bytes": flash, "ram_static_bytes": ram, "total_bytes": flash + ram}


def stack_high_water(elf: Path | str, settings: HilSettings, x0: Sequence[float], steps: int) -> int:
    """Stack high-water mark [B] after a short open-loop run through every code path on target.

    The run starts at ``x0`` (5,) and takes ``steps`` steps with the controller every step on the measurements
    θ = 0.6 + 0.01 sin k, φ = 0.01 k [rad].
    """
    with settings.session(elf) as s:
        _check_run(s, x0, steps)
        return int(s.target.stats().stack_high_water)


def _check_run(session: HilSession, x0: Sequence[float], steps: int) -> HilFeedback:
    """The check run of :func:`stack_high_water` on a started session; its feedback keeps every reply."""
    fb = session.feedback(x0)
    for k in range(int(steps)):
        fb.step(np.array([0.6 + 0.01 * np.sin(k), 0.01 * k]), k, True)
    return fb


def footprint(*, source_dir: Path | str, gen_dir: Path | str, elf: Path | str, elf_q: Path | str,
              stack_reserve: int, settings: HilSettings, check_steps: int, ekf: Mapping[str, Any],
              artifact: str) -> dict[str, Any]:
    """Build both images of a network and measure them: the content of a model's ``size.json``.

    Parameters
    ----------
    source_dir : path
        The firmware's source directory.
    gen_dir : path
        The network's generated sources.
    elf, elf_q : path
        Where the float and the Q15 image must land (``<dir>/firmware.elf``, ``<dir>/firmware_q.elf``: the
        build directory is their directory).
    stack_reserve : int
        Stack reserve [B] (config ``firmware.stack_reserve``).
    settings : HilSettings
        How QEMU runs the stack check (config ``firmware``).
    check_steps : int
        Steps of the stack check (config ``firmware.check_steps``, see :func:`stack_high_water`).
    ekf : mapping
        The config's ``ekf`` section: ``E0_init`` and ``v0_init`` complete :data:`STACK_CHECK_X0`.
    artifact : str
        Name of the output, for the warning of a missed target.

    Returns
    -------
    dict
        :func:`firmware_size` of the float image with its ``stack_high_water``, the same of the Q15 image under
        ``q15``, the kB convention, the target and the paper's footprint [B] and ``meets_targets`` (a missed
        target is recorded and warned about, not fatal).
    """
    sizes = {}
    x0 = np.array([*STACK_CHECK_X0, ekf["E0_init"], ekf["v0_init"]])
    for nn, elf_out in (("float", elf), ("q15", elf_q)):
        elf_out = Path(elf_out).resolve()
        built = build_firmware(source_dir, gen_dir, elf_out.parent, nn=nn, stack_reserve=int(stack_reserve),
                               target=elf_out.stem)
        size = firmware_size(built)
        size["stack_high_water"] = stack_high_water(built, settings, x0, check_steps)
        _log.info("%s: %s", nn, size)
        sizes[nn] = size
    result = dict(sizes["float"])
    result["q15"] = sizes["q15"]
    # Bytes throughout; the report's kB are 1000 B (the 16 kB target = 16,000 B, the paper's 51.32 kB).
    result["kB_convention"] = "1 kB = 1000 B"
    result["target_total_bytes"] = FOOTPRINT_TARGET_BYTES
    result["paper_total_bytes"] = paper.FOOTPRINT_BYTES
    result["meets_targets"] = meets_targets(
        {"total_bytes": result["total_bytes"], "q15_total_bytes": result["q15"]["total_bytes"]},
        {"total_bytes": FOOTPRINT_TARGET_BYTES, "q15_total_bytes": FOOTPRINT_TARGET_BYTES}, artifact)
    return result


def semihost_images(*, source_dir: Path | str, gen_dir: Path | str, images: Mapping[str, tuple[Path | str, Path | str]],
                    stack_reserve: int, settings: HilSettings, check_steps: int, ekf: Mapping[str, Any]) -> None:
    """Build the semihosting-link twins of UART images and check that both links give the same replies.

    Parameters
    ----------
    source_dir, gen_dir : path
        As for :func:`build_firmware`.
    images : mapping
        ``nn`` (``"float"``, ``"q15"``) to ``(uart_elf, semihost_elf)``: a built UART image and where its twin must
        land (the build directory is its directory).
    stack_reserve : int
        Stack reserve [B] (config ``firmware.stack_reserve``).
    settings : HilSettings
        How QEMU runs the check (config ``firmware``).
    check_steps : int
        Steps of the check, the run of :func:`stack_high_water` (config ``firmware.check_steps``).
    ekf : mapping
        The config's ``ekf`` section (the run's start, as in :func:`footprint`).

    Raises
    ------
    FirmwareBuildError
        If a twin's replies differ from its UART image's in the step, status, inputs or estimate, or its tick counts
        by more than :data:`TWIN_TICKS_TOLERANCE`.
    """
    x0 = np.array([*STACK_CHECK_X0, ekf["E0_init"], ekf["v0_init"]])
    for nn, (uart_elf, twin) in images.items():
        twin = Path(twin).resolve()
        built = build_firmware(source_dir, gen_dir, twin.parent, nn=nn, stack_reserve=int(stack_reserve),
                               target=twin.stem, link="semihost")
        (uart, uart_ticks), (semihost, semihost_ticks) = (
            _check_replies(elf, settings, x0, check_steps, link)
            for elf, link in ((uart_elf, "uart"), (built, "semihost")))
        differ = [k for k, (a, b) in enumerate(zip(uart, semihost)) if a != b]
        if differ:
            step = differ[0]
            raise FirmwareBuildError(f"the semihosting image {built} answers step {step} of the check run unlike its "
                                     f"UART twin {uart_elf} ({semihost[step]} against {uart[step]}): the links must "
                                     "carry the same numbers; rebuild both from the same sources")
        off = int(np.abs(uart_ticks - semihost_ticks).max(initial=0))
        if off > TWIN_TICKS_TOLERANCE:
            raise FirmwareBuildError(f"the semihosting image {built} counts up to {off} SysTick ticks more or fewer "
                                     f"for its EKF or network than its UART twin {uart_elf}; the same code must "
                                     f"take the same instructions (tolerance {TWIN_TICKS_TOLERANCE} ticks): rebuild "
                                     "both from the same sources")
        _log.info("%s: %s answers the %d check steps as %s (ticks within %d)", nn, built.name, check_steps,
                  Path(uart_elf).name, off)


def _check_replies(elf: Path | str, settings: HilSettings, x0: np.ndarray, steps: int,
                   link: str) -> tuple[list[tuple], np.ndarray]:
    """The replies of :func:`stack_high_water`'s run on ``link``: their step, status, inputs and estimate, and the
    EKF's and the network's tick counts, shape (steps, 2)."""
    with settings.session(elf, link=link) as s:
        fb = _check_run(s, x0, steps)
    numbers = [(r.k, r.status, r.u, r.u_prev, tuple(r.x_hat.tolist())) for r in fb.replies]
    return numbers, np.array([(r.ticks_ekf, r.ticks_nn) for r in fb.replies], dtype=np.int64).reshape(-1, 2)


def build_host_library(source_dir: Path | str, gen_dir: Path | str, out_dir: Path | str, *,
                       fixed: bool = False, extra_sources: Sequence[Path | str] = ()) -> Path:
    """Compile the firmware's EKF, network and step logic with the host gcc into ``libtowkite_fw.so`` (``fixed``:
    ``node_step`` calls the Q15 network, as ``firmware_q.elf`` does, in ``libtowkite_fw_q.so``).

    The flags keep IEEE single precision without contraction (``-ffp-contract=off``), so + − × ÷ round
    as libgcc's soft float does on the chip, and ``fastmath.h`` gives the EKF the firmware's own sinf, cosf and
    tanf: the host library computes what the image computes, bit for bit (:mod:`towkite.embedded.native`).
    ``source_dir`` is the firmware's source directory, ``gen_dir`` the generated sources; ``extra_sources`` are
    host-only units compiled with them, with the same flags (the closed loop of
    :func:`towkite.embedded.native.build_native_library`).
    """
    gcc = require_tool("gcc")
    src = _source_dir(source_dir) / "src"
    gen_dir = Path(gen_dir).resolve()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    lib = out_dir / ("libtowkite_fw_q.so" if fixed else "libtowkite_fw.so")
    srcs = [str(src / s) for s in HOST_SOURCES] + [str(gen_dir / "ekf_model.c")] + [str(s) for s in extra_sources]
    cmd = [gcc, *HOST_CFLAGS, f"-DNN_FIXED={int(bool(fixed))}", "-include", str(src / "fastmath.h"), f"-I{src}",
           f"-I{gen_dir}", "-o", str(lib), *srcs, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise FirmwareBuildError(f"host build failed:\n{proc.stderr[-3000:]}")
    return lib


class _NodeOut(ctypes.Structure):
    _fields_ = [("u", ctypes.c_float), ("u_prev", ctypes.c_float), ("x_hat", ctypes.c_float * STATE_DIM),
                ("ticks_ekf", ctypes.c_uint32), ("ticks_nn", ctypes.c_uint32)]


class HostFirmware:
    """The firmware's C (EKF, networks, step logic) in a host shared library, through ctypes."""

    def __init__(self, lib_path: Path | str) -> None:
        self.lib = ctypes.CDLL(str(lib_path))
        fp = ctypes.POINTER(ctypes.c_float)
        for f in (self.lib.nn_forward_f32, self.lib.nn_forward_q15):
            f.restype = ctypes.c_int
            f.argtypes = [fp, fp]
        self.lib.crc16_update.restype = ctypes.c_uint16
        self.lib.crc16_update.argtypes = [ctypes.c_uint16, ctypes.c_char_p, ctypes.c_size_t]
        self.lib.nn_tanhf.restype = ctypes.c_float
        self.lib.nn_tanhf.argtypes = [ctypes.c_float]
        self.lib.node_reset.argtypes = [fp]
        self.lib.node_step.argtypes = [ctypes.c_uint32, ctypes.c_int, fp, ctypes.POINTER(_NodeOut)]
        self.lib.node_step.restype = ctypes.c_int
        self.lib.ekf_covariance.restype = fp
        self.lib.ekf_reset.argtypes = [fp]
        self.lib.ekf_predict.argtypes = [ctypes.c_float]
        self.lib.ekf_update.argtypes = [fp]
        self.lib.ekf_update.restype = ctypes.c_int
        self.lib.ekf_state.restype = fp

    @staticmethod
    def _f32(values: Sequence[float]) -> ctypes.Array:
        arr = np.asarray(values, dtype=np.float32).ravel()
        return (ctypes.c_float * len(arr))(*arr.tolist())

    def nn_call(self, features: Sequence[float], fixed: bool = False) -> tuple[int, float]:
        """One network call: ``(return code, u)``; u is NaN where the code is not 0 (NN_OK)."""
        f = self.lib.nn_forward_q15 if fixed else self.lib.nn_forward_f32
        u = ctypes.c_float(float("nan"))
        rc = int(f(self._f32(features), ctypes.byref(u)))
        return rc, float(u.value) if rc == 0 else float("nan")

    def nn(self, features: np.ndarray, fixed: bool = False) -> np.ndarray:
        """Network output for each feature row (N, n_in); a row the network rejects raises."""
        rows = np.atleast_2d(np.asarray(features, dtype=np.float32))
        out = np.empty(len(rows))
        for i, r in enumerate(rows):
            rc, out[i] = self.nn_call(r, fixed)
            if rc != 0:
                raise FloatingPointError(f"the firmware network rejected feature row {i} {r.tolist()} (rc {rc})")
        return out

    def crc16(self, data: bytes) -> int:
        """The firmware's CRC-16/CCITT-FALSE of ``data``."""
        return int(self.lib.crc16_update(0xFFFF, bytes(data), len(data)))

    def tanh(self, x: np.ndarray) -> np.ndarray:
        """The firmware's rational tanh, elementwise."""
        return np.array([self.lib.nn_tanhf(float(v)) for v in np.ravel(x)], dtype=float)

    def reset(self, x0: Sequence[float]) -> None:
        """``node_reset``: filter at x0, u = u_prev = 0."""
        self.lib.node_reset(self._f32(x0))

    def step(self, k: int, y: Sequence[float], control_now: bool) -> tuple[float, float, np.ndarray]:
        """``node_step``: returns (u, u_prev, x_hat)."""
        out = _NodeOut()
        rc = self.lib.node_step(int(k), 1 if control_now else 0, self._f32(y), ctypes.byref(out))
        if rc != 0:
            raise FloatingPointError(f"firmware EKF or network met a non-finite value at step {k}")
        return float(out.u), float(out.u_prev), np.array(out.x_hat[:], dtype=float)

    def covariance_tri(self) -> np.ndarray:
        """Packed lower triangle of the firmware filter's P (15,)."""
        p = self.lib.ekf_covariance()
        return np.array([p[i] for i in range(15)], dtype=float)


def prepare_sources(root: Path | str, weights: dict[str, Any], ekf: Mapping[str, Any]) -> Path:
    """Write ``weights`` to ``root/weights.json`` and generate the firmware sources into ``root/gen``.

    ``ekf`` holds ``t_e`` [s] and the tuning ``Q``, ``R``, ``P0`` (e.g. :data:`towkite.paper.EKF`).
    """
    from towkite.artifacts import write_json_atomic
    from towkite.embedded.codegen import generate
    from towkite.model import KiteModel

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    write_json_atomic(weights, root / "weights.json", checksum=False)  # a network's file: no checksum field
    generate(root / "weights.json", root / "gen", KiteModel(), ekf["t_e"], ekf["Q"], ekf["R"], ekf["P0"])
    return root / "gen"

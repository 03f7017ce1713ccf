"""Building the firmware (make + arm-none-eabi-gcc), its footprint, a host build for tests, timing on target.

``build_firmware`` calls ``firmware/Makefile``; ``firmware_size`` reads ``arm-none-eabi-size -A``;
``build_host_library`` compiles the same EKF/network C with the host's gcc into a shared library that
:class:`HostFirmware` drives through ctypes (the numerical tests use it); ``measure_timing`` runs a
short closed loop under QEMU and converts SysTick counts into instructions and milliseconds;
``meets_targets`` checks measured figures against the issue's targets.
"""

from __future__ import annotations

import ctypes
import logging
import math
import subprocess
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from towkite.embedded.hil import (CPI_ASSUMED, TARGET_CLOCK_HZ, HilSession, ToolMissing, instructions_to_ms,
                         require_tool)

FIRMWARE_DIR = Path(__file__).resolve().parents[3] / "firmware"
HOST_SOURCES = ("ekf.c", "nn_f32.c", "nn_q15.c", "controller.c", "node.c", "fastmath.c", "crc16.c")

#: The paper's real-time check is made at t_c = 50 ms (§VI-D: 20.14 ms slack), whatever t_e or t_c the
#: config runs: ``slack_ms_at_50ms`` = SLACK_PERIOD_MS − (EKF + network + frame handling).
SLACK_PERIOD_MS = 50.0
#: Footprint target (issue 5: ≤ 16 kB) in bytes. Convention: 1 kB = 1000 B, as in the report and the
#: paper's 51.32 kB (``paper_total_bytes`` = 51,320 B).
FOOTPRINT_TARGET_BYTES = 16_000
#: Paper's footprint (§VI-D: 51.32 kB) in bytes.
PAPER_FOOTPRINT_BYTES = 51_320
#: Time-on-target targets [ms at the configured clock]: key of ``timing.json``'s ``targets`` → measured key.
TIMING_TARGETS_MS = {"ekf_ms": 1.5, "nn_ms": 1.0, "nnq_ms": 0.1}
TIMING_MEASURED_KEYS = {"ekf_ms": "ekf_ms_at_89MHz", "nn_ms": "nn_ms_at_89MHz", "nnq_ms": "nnq_ms_at_89MHz"}

_log = logging.getLogger(__name__)


class FirmwareBuildError(RuntimeError):
    """``make`` failed; the message carries its output."""


def build_firmware(gen_dir: Path | str, build_dir: Path | str, nn: str = "float", stack_reserve: int = 4096,
                   extra_cflags: str = "", target: str | None = None, jobs: int = 1) -> Path:
    """Build the firmware ELF.

    Parameters
    ----------
    gen_dir : path
        Directory of the generated sources (:func:`towkite.embedded.codegen.generate`).
    build_dir : path
        Build directory, outside ``firmware/``; the ELF is ``<build_dir>/<target>.elf``.
    nn : {"float", "q15"}
        Network build: float32 or Q15 fixed point.
    stack_reserve : int
        Stack reserve [bytes] the linker sets aside (and checks against the 96 kB RAM).
    extra_cflags : str
        Extra compiler flags (tests use ``-DBIG_STATIC_BUFFER=...``).
    target : str, optional
        ELF name without suffix (default ``firmware`` or ``firmware_q``).
    jobs : int
        Parallel make jobs.

    Returns
    -------
    pathlib.Path
        The ELF.

    Raises
    ------
    ToolMissing
        If the cross compiler or make is not installed.
    FirmwareBuildError
        If make fails (for instance a region overflow at link time).
    """
    if nn not in ("float", "q15"):
        raise ValueError(f"nn must be 'float' or 'q15', got {nn!r}")
    if int(stack_reserve) < 1024:
        raise ValueError(f"stack_reserve must be at least 1024 bytes, got {stack_reserve!r}")
    require_tool("arm-none-eabi-gcc")
    make = require_tool("make")
    build_dir = Path(build_dir).resolve()
    target = target or ("firmware" if nn == "float" else "firmware_q")
    cmd = [make, "-C", str(FIRMWARE_DIR), f"-j{int(jobs)}", f"GEN_DIR={Path(gen_dir).resolve()}",
           f"BUILD_DIR={build_dir}", f"NN={nn}", f"STACK_RESERVE={int(stack_reserve)}", f"TARGET={target}",
           f"EXTRA_CFLAGS={extra_cflags}"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise FirmwareBuildError(f"firmware build failed ({' '.join(cmd)}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return build_dir / f"{target}.elf"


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


def build_host_library(gen_dir: Path | str, out_dir: Path | str) -> Path:
    """Compile the firmware's EKF, network and step logic with the host gcc into ``libtowkite_fw.so``.

    The flags keep IEEE single precision without contraction (``-ffp-contract=off``), so + − × ÷ round
    as libgcc's soft float does on the chip; only the maths library (sinf, cosf, tanf) differs.
    """
    gcc = require_tool("gcc")
    gen_dir = Path(gen_dir).resolve()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    lib = out_dir / "libtowkite_fw.so"
    srcs = [str(FIRMWARE_DIR / "src" / s) for s in HOST_SOURCES] + [str(gen_dir / "ekf_model.c")]
    cmd = [gcc, "-shared", "-fPIC", "-O2", "-std=c11", "-ffp-contract=off", "-fno-fast-math",
           "-fsingle-precision-constant", "-Wdouble-promotion", "-Werror=double-promotion", "-DHOST_BUILD",
           "-DNN_FIXED=0", "-include", str(FIRMWARE_DIR / "src" / "fastmath.h"), f"-I{FIRMWARE_DIR / 'src'}", f"-I{gen_dir}", "-o", str(lib), *srcs, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise FirmwareBuildError(f"host build failed:\n{proc.stderr[-3000:]}")
    return lib


class _NodeOut(ctypes.Structure):
    _fields_ = [("u", ctypes.c_float), ("u_prev", ctypes.c_float), ("x_hat", ctypes.c_float * 5),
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


def measure_timing(elf: Path | str, elf_q: Path | str | None, y: np.ndarray, x0: Sequence[float],
                   control_every: int = 1, icount_shift: int = 6, clock_hz: float = TARGET_CLOCK_HZ,
                   cpi: float = CPI_ASSUMED) -> dict[str, Any]:
    """Instruction counts of the EKF, the network(s) and the frame handling on the target.

    The firmware is fed the measurement sequence ``y`` (n, 2) open loop with the controller every
    ``control_every`` steps. Counts are SysTick ticks under ``-icount shift`` divided by the measured
    ticks per instruction; times assume ``cpi`` cycles per instruction at ``clock_hz``. The slack is the
    paper's real-time check at t_c = :data:`SLACK_PERIOD_MS` (50 ms), independent of the loop's t_e.

    Returns
    -------
    dict
        The content of ``timing.json`` (maxima over the run, medians beside them).
    """
    from towkite.embedded.hil import replay

    ctrl = (np.arange(len(y)) % int(control_every)) == 0
    res: dict[str, Any] = {"cpi_assumed": float(cpi), "clock_hz": float(clock_hz), "icount_shift": int(icount_shift),
                           "steps": int(len(y)), "control_every": int(control_every),
                           "slack_period_ms": SLACK_PERIOD_MS}
    for tag, path in (("nn", elf), ("nnq", elf_q)):
        if path is None:
            continue
        with HilSession(path, icount_shift=icount_shift, clock_hz=clock_hz, cpi=cpi) as s:
            out = replay(s, x0, y, ctrl)
            stats = s.target.stats()
            tpi = s.ticks_per_instruction
        ekf = out["ticks_ekf"] / tpi
        nn = out["ticks_nn"][ctrl] / tpi
        frame = out["ticks_frame"][1:] / tpi if len(y) > 1 else out["ticks_frame"] / tpi
        res[f"{tag}_instructions"] = int(round(float(np.max(nn))))
        res[f"{tag}_instructions_median"] = int(round(float(np.median(nn))))
        res[f"{tag}_ms_at_89MHz"] = instructions_to_ms(np.max(nn), clock_hz, cpi)
        res[f"{tag}_stack_high_water"] = int(stats.stack_high_water)
        if tag == "nn":
            res["ticks_per_instruction"] = float(tpi)
            res["ekf_instructions"] = int(round(float(np.max(ekf))))
            res["ekf_instructions_median"] = int(round(float(np.median(ekf))))
            res["ekf_ms_at_89MHz"] = instructions_to_ms(np.max(ekf), clock_hz, cpi)
            res["frame_instructions"] = int(round(float(np.max(frame))))
            res["frame_ms_at_89MHz"] = instructions_to_ms(np.max(frame), clock_hz, cpi)
        busy = res["ekf_ms_at_89MHz"] + res[f"{tag}_ms_at_89MHz"] + res["frame_ms_at_89MHz"]
        res["slack_ms_at_50ms" if tag == "nn" else "slack_ms_at_50ms_q"] = float(SLACK_PERIOD_MS - busy)
    return res


def meets_targets(measured: Mapping[str, Any], targets: Mapping[str, float], artifact: str,
                  keys: Mapping[str, str] | None = None, logger: logging.Logger | None = None) -> dict[str, bool]:
    """``{name: measured ≤ target}`` for every target; a missed or unmeasured one is logged as a warning.

    Parameters
    ----------
    measured : mapping
        The artifact's figures.
    targets : mapping
        Target (upper bound) of each figure, by name.
    artifact : str
        The artifact's name for the warning (e.g. ``results/firmware/timing.json``).
    keys : mapping, optional
        Key of ``measured`` for a target name (default: the name itself).
    logger : logging.Logger, optional
        Where the warnings go (default: this module's logger).

    Returns
    -------
    dict of bool
        ``False`` for a figure above its target, missing or NaN. The pipeline does not fail on a miss.
    """
    log = logger or _log
    keys = keys or {}
    met = {}
    for name, target in targets.items():
        key = keys.get(name, name)
        value = measured.get(key)
        ok = isinstance(value, (int, float)) and not math.isnan(float(value)) and float(value) <= float(target)
        met[name] = bool(ok)
        if not ok:
            what = "not measured" if value is None else f"{value!r}"
            msg = f"TARGET MISSED in {artifact}: {key} = {what}, target <= {target!r}"
            log.warning(msg)
            print(f"WARNING: {msg}", file=sys.stderr)
    return met


__all__ = ["build_firmware", "firmware_size", "build_host_library", "HostFirmware", "measure_timing",
           "FirmwareBuildError", "ToolMissing", "FIRMWARE_DIR", "SLACK_PERIOD_MS", "FOOTPRINT_TARGET_BYTES",
           "PAPER_FOOTPRINT_BYTES", "TIMING_TARGETS_MS", "TIMING_MEASURED_KEYS", "meets_targets"]


#: The paper's EKF settings (config ``ekf:``), used by the firmware tests and benchmarks.
PAPER_EKF = {"Q": [0.001, 0.001, 0.05, 0.005, 1.0], "R": [0.01, 0.01], "P0": [0.01, 0.01, 0.01, 0.1, 0.2],
             "t_e": 0.05}


def prepare_sources(root: Path | str, weights: dict[str, Any], ekf: dict[str, Any] | None = None) -> Path:
    """Write ``weights`` to ``root/weights.json`` and generate the firmware sources into ``root/gen``."""
    from towkite.artifacts import write_json_atomic
    from towkite.embedded.codegen import generate
    from towkite.model import KiteModel

    ekf = ekf or PAPER_EKF
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    write_json_atomic(weights, root / "weights.json")
    generate(root / "weights.json", root / "gen", KiteModel(), ekf["t_e"], ekf["Q"], ekf["R"], ekf["P0"])
    return root / "gen"

"""Hardware in the loop: the firmware under QEMU (mps2-an385, Cortex-M3) as an :class:`OutputFeedback`.

The host runs the plant and the noise; the firmware runs the EKF every t_e and the network every t_c.
They talk over the emulated CMSDK UART0, which QEMU connects to a loopback TCP socket.

Framing (mirrors ``firmware/src/protocol.h``): ``A5 5A type len payload[len] crc16`` with the
CRC-16/CCITT-FALSE over type, len and payload, little endian throughout. A frame that fails its CRC
or header check is rejected and counted on both sides and never acted on; the firmware answers a bad
request with a NACK, and a repeated step index makes it resend its last reply unchanged, so the host
can retry safely.

Typical use::

    with HilSession(elf) as hil:            # starts QEMU, always reaps it
        fb = hil.feedback(x0_hat)           # resets the firmware's filter to x0_hat
        out = fb.step(y, k, control_now)    # -> FeedbackOutput
"""

from __future__ import annotations

import binascii
import contextlib
import os
import shutil
import socket
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from towkite.sim.control import FeedbackOutput

INSTALL_HINT = ("apt-get install --no-install-recommends gcc-arm-none-eabi libnewlib-arm-none-eabi "
                "qemu-system-arm")

SYNC = b"\xA5\x5A"
MSG_STEP, MSG_RESET, MSG_SHUTDOWN, MSG_STATS, MSG_CALIB = 0x01, 0x02, 0x03, 0x04, 0x05
MSG_STEP_REPLY, MSG_RESET_ACK, MSG_STATS_REPLY, MSG_CALIB_REPLY, MSG_NACK = 0x81, 0x82, 0x84, 0x85, 0xEE
NACK_REASONS = {1: "bad CRC", 2: "bad header", 3: "step out of sequence", 4: "step before reset",
                5: "non-finite value"}
#: ``status`` of a STEP reply (protocol.h STEP_STATUS_*), as recorded in the table's ``status`` column.
STEP_STATUS = {0: "ok", 1: "repeat"}
_STEP_REPLY = struct.Struct("<IBff5fIIIHHHH")
_STATS = struct.Struct("<HHHHIIIIB")
_NACK = struct.Struct("<BBHHHH")
_REPLY_LEN = {MSG_STEP_REPLY: _STEP_REPLY.size, MSG_RESET_ACK: _STATS.size, MSG_STATS_REPLY: _STATS.size,
              MSG_CALIB_REPLY: 8, MSG_NACK: _NACK.size}
#: Bytes of a frame header (sync, type, len) and of a frame around its payload (header and CRC).
HEADER_LEN, FRAME_OVERHEAD = 4, 6

#: Processor clock of QEMU's mps2-an385 (SysTick counts it) [Hz].
MPS2_SYSCLK_HZ = 25_000_000
#: The paper's chip: 89 MHz, and the cycles per instruction assumed for converting counts to time.
TARGET_CLOCK_HZ = 89e6
CPI_ASSUMED = 1.25


class HilError(RuntimeError):
    """The target did not answer as the protocol requires."""


class HilTimeout(HilError):
    """No reply within the timeout."""


class HilTargetDied(HilError):
    """QEMU exited or closed the link."""


class ToolMissing(RuntimeError):
    """The cross toolchain or QEMU is not installed."""


def require_tool(name: str) -> str:
    """Path of the executable ``name``, or :class:`ToolMissing` saying what to install."""
    path = shutil.which(name)
    if path is None:
        raise ToolMissing(f"'{name}' was not found on PATH. Install the firmware toolchain and emulator with:\n"
                          f"  {INSTALL_HINT}")
    return path


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, unreflected, no final xor; check value
    ``crc16(b"123456789") == 0x29B1``), by ``binascii.crc_hqx``, which is that CRC with the init passed in."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(msg_type: int, payload: bytes = b"") -> bytes:
    """A complete frame of ``msg_type`` with ``payload`` (at most 64 bytes)."""
    if len(payload) > 64:
        raise ValueError(f"payload of {len(payload)} bytes exceeds 64")
    body = bytes([msg_type, len(payload)]) + payload
    return SYNC + body + struct.pack("<H", crc16(body))


def encode_step(k: int, y: Sequence[float], control_now: bool) -> bytes:
    """STEP request: step index ``k``, measurement ``y = [θ, φ]`` [rad], controller flag."""
    return encode_frame(MSG_STEP, struct.pack("<IBff", int(k), 1 if control_now else 0, float(y[0]), float(y[1])))


@dataclass(frozen=True)
class StepReply:
    """The firmware's answer to one step (SysTick tick counts of this step and error counters)."""

    k: int
    status: int
    u: float
    u_prev: float
    x_hat: np.ndarray
    ticks_ekf: int
    ticks_nn: int
    ticks_frame: int
    err_crc: int
    err_header: int
    err_seq: int
    err_value: int


@dataclass(frozen=True)
class TargetStats:
    """Counters and stack use reported by the firmware."""

    err_crc: int
    err_header: int
    err_seq: int
    err_value: int
    sync_skipped: int
    stack_high_water: int
    stack_reserve: int
    uart_overruns: int
    nn_fixed: bool


@dataclass
class HostCounters:
    """Frames the host rejected and retries it made."""

    bad_crc: int = 0
    bad_header: int = 0
    sync_skipped: int = 0
    nacks: int = 0
    retries: int = 0


#: Default of ``QemuTarget.spin_s`` / ``HilSession.spin_s``: how long a reply is polled before blocking [s].
REPLY_POLL_S = 0.005


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class QemuTarget:
    """QEMU running one firmware ELF with UART0 on a loopback TCP port; a context manager.

    Parameters
    ----------
    elf : path
        Firmware image.
    icount_shift : int
        ``-icount shift=N``: every instruction advances virtual time by 2^N ns (deterministic counts).
    timeout_s : float
        Reply timeout of one request [s].
    start_timeout_s : float
        Time allowed for QEMU to open its port [s].
    spin_s : float
        How long a reply is polled for, without sleeping, before the blocking wait [s]. On a virtual machine an
        idle core takes long to wake: measured here, a 200-step round trip had a median of 2.1 ms with a
        blocking wait on an otherwise idle machine and 0.65 ms with one core kept busy; polling keeps the
        waiting core awake for the ~0.5 ms a step takes. 0 disables it. On a loaded machine it costs: with
        another CPU-bound job on the second core, 4 runs × 70 s took 13.0 s polled and 6.2 s blocking (the
        poll takes the core QEMU needs), so the pipeline's HIL campaigns block (``firmware.reply_poll_s: 0``).
    """

    def __init__(self, elf: Path | str, icount_shift: int = 6, timeout_s: float = 5.0,
                 start_timeout_s: float = 10.0, spin_s: float = REPLY_POLL_S) -> None:
        self.elf = Path(elf)
        if not self.elf.is_file():
            raise FileNotFoundError(f"firmware image {self.elf} does not exist (build it with the 'firmware' rule)")
        if not 0 <= int(icount_shift) <= 10:
            raise ValueError(f"icount_shift must be in [0, 10], got {icount_shift!r}")
        self.icount_shift = int(icount_shift)
        self.timeout_s = float(timeout_s)
        self.start_timeout_s = float(start_timeout_s)
        if not 0.0 <= float(spin_s) < self.timeout_s:
            raise ValueError(f"spin_s must be in [0, timeout_s = {self.timeout_s}) s, got {spin_s!r}")
        self.spin_s = float(spin_s)
        self.qemu = require_tool("qemu-system-arm")
        self.proc: subprocess.Popen | None = None
        self.sock: socket.socket | None = None
        self.counters = HostCounters()
        self._buf = bytearray()
        self._rcvlowat = 1  # the socket's SO_RCVLOWAT; None once the platform refused to set it
        self._stderr = None

    # -- lifecycle ------------------------------------------------------------------------------
    @staticmethod
    def environment() -> dict[str, str]:
        """QEMU's environment: ours, with no audio backend unless one is set (QEMU_AUDIO_DRV=none)."""
        env = dict(os.environ)
        env.setdefault("QEMU_AUDIO_DRV", "none")
        return env

    def command(self, port: int) -> list[str]:
        """The QEMU command line for ``port``."""
        return [self.qemu, "-M", "mps2-an385", "-display", "none", "-monitor", "none",
                "-semihosting-config", "enable=on,target=native", "-icount", f"shift={self.icount_shift}",
                "-serial", f"tcp:127.0.0.1:{port},server=on,wait=on,nodelay=on", "-kernel", str(self.elf)]

    def __enter__(self) -> "QemuTarget":
        try:
            self.start()
        except BaseException:
            self.close(graceful=False)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(graceful=exc_type is None)

    def start(self) -> None:
        """Start QEMU on a free port and connect (retrying if the port was taken meanwhile)."""
        last = ""
        for _attempt in range(3):
            port = free_port()
            self._stderr = tempfile.TemporaryFile()
            self.proc = subprocess.Popen(self.command(port), stdin=subprocess.DEVNULL, stdout=self._stderr,
                                         stderr=self._stderr, env=self.environment())
            deadline = time.monotonic() + self.start_timeout_s
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    break
                try:
                    sock = socket.create_connection(("127.0.0.1", port), timeout=0.5)
                except OSError:
                    time.sleep(0.02)
                    continue
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.settimeout(self.timeout_s)
                self.sock = sock
                self._rcvlowat = 1
                return
            last = self.stderr_text()
            self._reap(kill=True)
        raise HilTargetDied(f"QEMU did not open its serial port; stderr:\n{last}")

    def stderr_text(self) -> str:
        """What QEMU has written to stdout/stderr so far."""
        if self._stderr is None:
            return ""
        try:
            self._stderr.seek(0)
            return self._stderr.read().decode(errors="replace")[-4000:]
        except (OSError, ValueError):
            return ""

    def _reap(self, kill: bool) -> None:
        if self.sock is not None:
            with contextlib.suppress(OSError):
                self.sock.close()
            self.sock = None
        if self.proc is not None:
            if kill and self.proc.poll() is None:
                self.proc.kill()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self.proc = None

    def close(self, graceful: bool = True) -> TargetStats | None:
        """Stop the target: ask it to end QEMU (graceful), then kill what is left. Always reaps QEMU."""
        stats = None
        if graceful and self.proc is not None and self.sock is not None and self.proc.poll() is None:
            try:
                stats = self.shutdown()
                self.proc.wait(timeout=5)
            except (HilError, OSError, subprocess.TimeoutExpired):
                pass
        self._reap(kill=True)
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        return stats

    # -- frames ---------------------------------------------------------------------------------
    def send_raw(self, data: bytes) -> None:
        """Write bytes to the target as they are (tests use it to send corrupted frames)."""
        assert self.sock is not None, "target not started"
        try:
            self.sock.sendall(data)
        except OSError as e:
            raise self._died(f"sending failed ({e})") from e

    def _died(self, what: str) -> HilTargetDied:
        code = self.proc.poll() if self.proc is not None else None
        return HilTargetDied(f"{what}; QEMU exit code {code}; stderr:\n{self.stderr_text()}")

    def _poll(self) -> bytes | None:
        """Bytes that arrive within ``spin_s``, polled without sleeping; None if none did."""
        deadline = time.perf_counter() + self.spin_s
        self.sock.setblocking(False)  # a socket with a timeout would wait in poll() before each recv
        try:
            while time.perf_counter() < deadline:
                try:
                    return self.sock.recv(4096)
                except BlockingIOError:
                    continue
            return None
        finally:
            self.sock.settimeout(self.timeout_s)

    def _wake_after(self, n_bytes: int) -> None:
        """Let a blocking wait return only once ``n_bytes`` (≥ 1) are readable (``SO_RCVLOWAT``).

        The firmware writes its reply a byte at a time and QEMU sends every byte as its own TCP segment
        (``nodelay``), so without a low-water mark each of the 59 bytes of a step reply can wake the host:
        measured 8 wake-ups per step, with the mark 1.5 (the header, then the rest), and the host's CPU per
        round trip 0.09 → 0.06 ms. The bytes, hence the replies, are the same. ``receive`` asks only for
        the bytes it needs before its next decision, so no frame waits for bytes that are not coming, and a
        closed link or a timeout is reported as before. Where the option cannot be set, nothing changes.

        Parameters
        ----------
        n_bytes : int
            Bytes [B] that must be readable before a blocking ``recv`` returns.
        """
        if self._rcvlowat is None or self._rcvlowat == n_bytes:
            return
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVLOWAT, n_bytes)
            self._rcvlowat = n_bytes
        except (OSError, AttributeError):
            self._rcvlowat = None

    def _fill(self, context: str, n_bytes: int = 1) -> None:
        """Append what arrives to the receive buffer.

        Parameters
        ----------
        context : str
            What the reply is for, named in a timeout or link error.
        n_bytes : int
            Bytes [B] the caller needs before it can decide anything; the wait returns once that many have
            arrived (fewer only when the link closes).
        """
        assert self.sock is not None
        self._wake_after(max(1, int(n_bytes)))
        try:
            chunk = self._poll() if self.spin_s > 0 else None
            if chunk is None:
                chunk = self.sock.recv(4096)
        except socket.timeout as e:
            code = self.proc.poll() if self.proc is not None else None
            if code is not None:
                raise self._died(f"no reply to {context}: QEMU exited") from e
            raise HilTimeout(f"no reply to {context} within {self.timeout_s} s (QEMU still running, "
                             f"pid {self.proc.pid if self.proc else '?'}); stderr:\n{self.stderr_text()}") from e
        except OSError as e:
            raise self._died(f"link broke waiting for {context} ({e})") from e
        if not chunk:
            raise self._died(f"QEMU closed the link waiting for {context}")
        self._buf += chunk

    def receive(self, context: str) -> tuple[int, bytes]:
        """Next valid frame ``(type, payload)``; invalid frames are counted and skipped."""
        buf = self._buf
        while True:
            i = buf.find(SYNC)
            if i < 0:
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                self.counters.sync_skipped += len(buf) - keep
                del buf[: len(buf) - keep]
                self._fill(context, HEADER_LEN - len(buf))  # any frame starts with a whole header
                continue
            if i > 0:
                self.counters.sync_skipped += i
                del buf[:i]
            if len(buf) < HEADER_LEN:
                self._fill(context, HEADER_LEN - len(buf))
                continue
            msg_type, length = buf[2], buf[3]
            if _REPLY_LEN.get(msg_type) != length:
                self.counters.bad_header += 1
                del buf[:2]
                continue
            if len(buf) < FRAME_OVERHEAD + length:
                self._fill(context, FRAME_OVERHEAD + length - len(buf))
                continue
            body = bytes(buf[2: 4 + length])
            crc = buf[4 + length] | (buf[5 + length] << 8)
            if crc16(body) != crc:
                self.counters.bad_crc += 1
                del buf[:2]
                continue
            del buf[: 6 + length]
            return msg_type, body[2:]

    def request(self, frame: bytes, expect: int, context: str, retries: int = 2) -> bytes:
        """Send ``frame`` and return the payload of the ``expect`` reply; a NACK for a bad CRC is retried."""
        for attempt in range(retries + 1):
            self.send_raw(frame)
            msg_type, payload = self.receive(context)
            if msg_type == expect:
                return payload
            if msg_type == MSG_NACK:
                self.counters.nacks += 1
                reason, rtype, *counts = _NACK.unpack(payload)
                if reason == 1 and attempt < retries:
                    self.counters.retries += 1
                    continue
                raise HilError(f"target rejected {context}: {NACK_REASONS.get(reason, reason)} "
                               f"(type 0x{rtype:02x}, target counters crc/header/seq/value = {counts})")
            raise HilError(f"unexpected reply type 0x{msg_type:02x} to {context}")
        raise HilError(f"{context}: no valid reply after {retries} retries")

    # -- messages -------------------------------------------------------------------------------
    def reset(self, x0: Sequence[float]) -> TargetStats:
        """Start a run: the firmware's filter at ``x0 = [θ, φ, ψ, E0, v0]``, u = u_prev = 0."""
        x0 = np.asarray(x0, dtype=float).reshape(5)
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be finite, got {x0.tolist()}")
        return TargetStats(*_STATS.unpack(self.request(encode_frame(MSG_RESET, struct.pack("<5f", *x0)),
                                                       MSG_RESET_ACK, "reset")))

    def step(self, k: int, y: Sequence[float], control_now: bool) -> StepReply:
        """Process step ``k`` with measurement ``y`` on the target."""
        payload = self.request(encode_step(k, y, control_now), MSG_STEP_REPLY, f"step {k}")
        v = _STEP_REPLY.unpack(payload)
        reply = StepReply(v[0], v[1], v[2], v[3], np.array(v[4:9], dtype=float), *v[9:])
        if reply.k != k:
            raise HilError(f"reply to step {k} carries step {reply.k}")
        return reply

    def stats(self) -> TargetStats:
        """Error counters and stack high-water mark of the target."""
        return TargetStats(*_STATS.unpack(self.request(encode_frame(MSG_STATS), MSG_STATS_REPLY, "stats")))

    def calibrate(self, n: int = 20000) -> float:
        """SysTick ticks per instruction, from two loops of 2n and 4n instructions."""
        t1 = struct.unpack("<II", self.request(encode_frame(MSG_CALIB, struct.pack("<I", n)),
                                               MSG_CALIB_REPLY, "calibration"))[1]
        t2 = struct.unpack("<II", self.request(encode_frame(MSG_CALIB, struct.pack("<I", 2 * n)),
                                               MSG_CALIB_REPLY, "calibration"))[1]
        return (t2 - t1) / (2.0 * n)

    def shutdown(self) -> TargetStats:
        """Ask the firmware to end QEMU (semihosting exit); returns its last counters."""
        payload = self.request(encode_frame(MSG_SHUTDOWN), MSG_STATS_REPLY, "shutdown")
        return TargetStats(*_STATS.unpack(payload))

    def ticks_per_instruction_nominal(self) -> float:
        """SysTick ticks per instruction implied by the icount shift and the 25 MHz clock."""
        return MPS2_SYSCLK_HZ * 2.0**self.icount_shift / 1e9


def instructions_to_ms(instructions: float, clock_hz: float = TARGET_CLOCK_HZ, cpi: float = CPI_ASSUMED) -> float:
    """Time [ms] of ``instructions`` on the paper's chip at ``clock_hz`` and ``cpi`` cycles per instruction."""
    return float(instructions) * cpi / clock_hz * 1e3


@dataclass
class HilFeedback:
    """The firmware as an :class:`towkite.sim.control.OutputFeedback` (EKF + network on target).

    ``solve_s`` is the network's time on the configured chip (instruction count × ``cpi`` / ``clock_hz``,
    config ``firmware.cpi_assumed`` and ``firmware.clock_mhz``), not the host's wall time. ``status`` is the
    firmware's reply status (:data:`STEP_STATUS`: ``"ok"``, ``"repeat"``) where the controller ran or where
    it is not ``"ok"``, else ``""``. ``replies`` keeps every :class:`StepReply` and ``round_trip_s`` the host
    round trips.
    """

    target: QemuTarget
    ticks_per_instruction: float
    clock_hz: float = TARGET_CLOCK_HZ
    cpi: float = CPI_ASSUMED
    replies: list[StepReply] = field(default_factory=list)
    round_trip_s: list[float] = field(default_factory=list)
    keep_replies: bool = True

    def step(self, y: np.ndarray, k: int, control_now: bool) -> FeedbackOutput:
        """Send ``y`` and ``k`` to the firmware and return its input and estimate."""
        y = np.asarray(y, dtype=float).reshape(2)
        if not np.all(np.isfinite(y)):
            raise ValueError(f"measurement of step {k} must be finite, got {y.tolist()}")
        t0 = time.perf_counter()
        r = self.target.step(k, y, control_now)
        self.round_trip_s.append(time.perf_counter() - t0)
        if self.keep_replies:
            self.replies.append(r)
        solve_s = (instructions_to_ms(r.ticks_nn / self.ticks_per_instruction, self.clock_hz, self.cpi) / 1e3
                   if control_now else 0.0)
        status = STEP_STATUS.get(r.status, f"status {r.status}")
        return FeedbackOutput(u=float(r.u), x_hat=r.x_hat.copy(), u_prev=float(r.u_prev),
                              status=status if control_now or r.status != 0 else "", solve_s=solve_s)


class HilSession:
    """One QEMU process for many runs: ``feedback(x0)`` resets the firmware and returns a :class:`HilFeedback`.

    Parameters
    ----------
    elf : path
        Firmware image (``firmware.elf`` or ``firmware_q.elf``).
    icount_shift, timeout_s, spin_s
        See :class:`QemuTarget`.
    clock_hz, cpi
        Clock [Hz] and cycles per instruction converting the network's instruction count into ``solve_s``
        (config ``firmware.clock_mhz`` × 1e6 and ``firmware.cpi_assumed``; the defaults are the issue's
        89 MHz and 1.25).
    """

    def __init__(self, elf: Path | str, icount_shift: int = 6, timeout_s: float = 5.0,
                 clock_hz: float = TARGET_CLOCK_HZ, cpi: float = CPI_ASSUMED, spin_s: float = REPLY_POLL_S) -> None:
        if not (float(clock_hz) > 0 and float(cpi) > 0):
            raise ValueError(f"clock_hz and cpi must be positive, got {clock_hz!r} and {cpi!r}")
        self.target = QemuTarget(elf, icount_shift=icount_shift, timeout_s=timeout_s, spin_s=spin_s)
        self.clock_hz = float(clock_hz)
        self.cpi = float(cpi)
        self.ticks_per_instruction = float("nan")
        self.final_stats: TargetStats | None = None

    def __enter__(self) -> "HilSession":
        self.target.__enter__()
        try:
            self.ticks_per_instruction = self.target.calibrate()
        except BaseException:
            self.target.close(graceful=False)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.final_stats = self.target.close(graceful=exc_type is None)

    def feedback(self, x0: Sequence[float]) -> HilFeedback:
        """Reset the firmware's filter to ``x0`` and return the feedback of a new run."""
        self.target.reset(x0)
        return HilFeedback(self.target, self.ticks_per_instruction, self.clock_hz, self.cpi)


def replay(session: HilSession, x0: Sequence[float], y: np.ndarray, ctrl: np.ndarray) -> dict[str, np.ndarray]:
    """Feed a recorded measurement sequence to the firmware open loop, step for step.

    Parameters
    ----------
    session : HilSession
        A running target.
    x0 : array_like, shape (5,)
        Initial estimate of the recorded run.
    y : array_like, shape (n, 2)
        Measurements ``y_theta, y_phi`` of the run [rad].
    ctrl : array_like of bool, shape (n,)
        Where the controller was evaluated.

    Returns
    -------
    dict
        ``u`` (n,), ``u_prev`` (n,), ``x_hat`` (n, 5), ``ticks_ekf``, ``ticks_nn``, ``ticks_frame`` (n,).
    """
    y = np.asarray(y, dtype=float)
    ctrl = np.asarray(ctrl, dtype=bool)
    if y.ndim != 2 or y.shape[1] != 2 or ctrl.shape != (y.shape[0],):
        raise ValueError(f"replay needs y (n, 2) and ctrl (n,), got {y.shape} and {ctrl.shape}")
    session.target.reset(x0)
    n = y.shape[0]
    out = {"u": np.empty(n), "u_prev": np.empty(n), "x_hat": np.empty((n, 5)),
           "ticks_ekf": np.empty(n, dtype=np.int64), "ticks_nn": np.empty(n, dtype=np.int64),
           "ticks_frame": np.empty(n, dtype=np.int64)}
    for k in range(n):
        r = session.target.step(k, y[k], bool(ctrl[k]))
        out["u"][k], out["u_prev"][k], out["x_hat"][k] = r.u, r.u_prev, r.x_hat
        out["ticks_ekf"][k], out["ticks_nn"][k], out["ticks_frame"][k] = r.ticks_ekf, r.ticks_nn, r.ticks_frame
    return out


def environment_check() -> None:
    """Raise :class:`ToolMissing` naming the package to install if the toolchain or QEMU is absent."""
    for tool in ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm"):
        require_tool(tool)


__all__ = [
    "HilError", "HilTimeout", "HilTargetDied", "ToolMissing", "QemuTarget", "HilSession", "HilFeedback",
    "StepReply", "TargetStats", "replay", "require_tool", "environment_check", "encode_frame", "encode_step",
    "crc16", "instructions_to_ms", "free_port", "INSTALL_HINT", "CPI_ASSUMED", "TARGET_CLOCK_HZ", "STEP_STATUS",
    "hil_twin_pairs", "closed_loop_comparison", "run_rows", "replay_run", "X_HAT_COLUMNS", "X_HAT_UNITS",
]

# ------------------------------------------------------------------------------------------ agreement

#: Estimate columns of a DESIGN §3 table, in the firmware's state order.
X_HAT_COLUMNS = ("theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat")
#: Units of the estimate components (the replay differences are absolute, in these units).
X_HAT_UNITS = ("rad", "rad", "rad", "-", "m/s")
#: Fields a HIL campaign and its host twin must share (same draws, same loop, same network).
TWIN_FIELDS = ("model", "eta", "t_c", "noise_std", "runs", "duration", "draw_set")


def hil_twin_pairs(campaigns: dict[str, dict]) -> list[dict[str, str]]:
    """Pairs (HIL campaign, host twin) of a config's ``campaigns`` section.

    Every campaign with ``source: hil`` is paired with the host ``nn`` campaign of the same model, η, t_c,
    noise, runs, duration and draw set (the fixed-point ``nnq`` columns compare with the float host network).
    Among several such campaigns the one named like the HIL campaign without ``hil_`` (``hil_nnq_X`` →
    ``nn_X``) is taken.

    Returns
    -------
    list of dict
        ``{"hil": name, "host": name, "controller": "nn" | "nnq"}`` in config order.

    Raises
    ------
    ValueError
        If a HIL campaign has no host twin, or several none of which is named like it.
    """
    pairs = []
    for name, cfg in campaigns.items():
        if cfg.get("source", "host") != "hil":
            continue
        cands = [h for h, c in campaigns.items()
                 if c.get("source", "host") == "host" and c.get("controller") == "nn"
                 and all(c.get(f) == cfg.get(f) for f in TWIN_FIELDS)]
        stem = name[4:] if name.startswith("hil_") else name
        preferred = [stem, stem.replace("nnq_", "nn_", 1)]
        pick = next((p for p in preferred if p in cands), cands[0] if len(cands) == 1 else None)
        if pick is None:
            raise ValueError(f"HIL campaign {name!r} has {'no' if not cands else 'several'} host twin(s) "
                             f"{cands} (same {', '.join(TWIN_FIELDS)} and controller nn, source host)")
        pairs.append({"hil": name, "host": pick, "controller": str(cfg.get("controller"))})
    return pairs


def closed_loop_comparison(hil_frame, host_frame, h_min: float) -> dict[str, float]:
    """Table II thrust and violations of a HIL campaign beside its host twin (same draws).

    ``thrust_rel_diff`` = |thrust_hil − thrust_host| / thrust_host of the mean ``thrust_kN`` over all rows.
    """
    from towkite.sim.metrics import campaign_metrics

    if sorted(hil_frame["run"].unique()) != sorted(host_frame["run"].unique()):
        raise ValueError("HIL and host campaigns cover different runs: "
                         f"{sorted(hil_frame['run'].unique())[:5]}... vs {sorted(host_frame['run'].unique())[:5]}...")
    if len(hil_frame) != len(host_frame):
        raise ValueError(f"HIL and host campaigns have {len(hil_frame)} and {len(host_frame)} rows")
    m_hil = campaign_metrics(hil_frame, h_min)
    m_host = campaign_metrics(host_frame, h_min)
    rel = abs(m_hil["thrust_avg_kN"] - m_host["thrust_avg_kN"]) / abs(m_host["thrust_avg_kN"])
    return {"thrust_hil_kN": m_hil["thrust_avg_kN"], "thrust_host_kN": m_host["thrust_avg_kN"],
            "thrust_rel_diff": float(rel),
            "violation_avg_hil_m": m_hil["violation_avg_m"], "violation_avg_host_m": m_host["violation_avg_m"],
            "violation_max_hil_m": m_hil["violation_max_m"], "violation_max_host_m": m_host["violation_max_m"],
            "runs": int(m_hil["runs"])}


def run_rows(frame, run: int):
    """The rows of run ``run`` of a DESIGN §3 table, in time order."""
    rows = frame[frame["run"] == run].sort_values("t")
    if len(rows) == 0:
        raise ValueError(f"run {run} is not in the table (runs {sorted(frame['run'].unique())[:10]})")
    return rows


def replay_run(session: HilSession, rows, x0_hat: Sequence[float]) -> dict[str, Any]:
    """Replay one recorded host run (DESIGN §3 rows of one run) on the firmware and compare.

    The firmware gets the run's measurements ``y_theta, y_phi`` and controller flags ``ctrl`` open loop,
    step for step, from the run's initial estimate ``x0_hat``; its u and x̂ are compared with the host's
    columns ``u`` and :data:`X_HAT_COLUMNS` row by row.

    Returns
    -------
    dict
        ``max_abs_du`` (all steps), ``max_abs_du_ctrl`` (steps where the controller ran),
        ``max_abs_dx`` (over all five components), ``max_abs_dx_per_state`` {column: value} (absolute, in the
        state's own units), ``max_abs_dx_angles`` (θ̂, φ̂, ψ̂ only), ``steps``.
    """
    y = rows[["y_theta", "y_phi"]].to_numpy(dtype=float)
    ctrl = rows["ctrl"].to_numpy(dtype=bool)
    fw = replay(session, x0_hat, y, ctrl)
    x_host = rows[list(X_HAT_COLUMNS)].to_numpy(dtype=float)
    du = np.abs(fw["u"] - rows["u"].to_numpy(dtype=float))
    dx = np.abs(fw["x_hat"] - x_host)
    per = dx.max(axis=0)
    return {"max_abs_du": float(du.max()), "max_abs_du_ctrl": float(du[ctrl].max()) if ctrl.any() else 0.0,
            "max_abs_dx": float(dx.max()), "max_abs_dx_angles": float(per[:3].max()),
            "max_abs_dx_per_state": {c: float(v) for c, v in zip(X_HAT_COLUMNS, per)},
            "argmax_dx_state": X_HAT_COLUMNS[int(np.argmax(per))], "steps": int(len(rows))}

"""The firmware under QEMU (mps2-an385, Cortex-M3): the emulator process, its serial link, the tools it needs.

:class:`QemuTarget` starts QEMU, connects, talks to the firmware in the frames of :mod:`towkite.embedded.protocol`
and always reaps the process. The frames travel over one of two links (:data:`LINKS`), which carry the same bytes:

* ``uart``: the emulated CMSDK UART0 on a Unix-domain stream socket, the link of the images a chip runs
  (``firmware.elf``, ``firmware_q.elf``). A Unix socket rather than loopback TCP: the same bytes at about 9 % less
  QEMU CPU per closed-loop step (docs/measurements.md#2026-12-18-cheaper-steps-outside-the-solver). The UART holds
  one received byte, so every byte is a round trip between QEMU's I/O thread and its CPU thread.
* ``semihost``: ARM semihosting reads and writes of two named pipes in QEMU's working directory, a whole frame per
  system call, for the images built with ``LINK=semihost`` (``firmware_semihost.elf``, ``firmware_q_semihost.elf``;
  emulator only: on a chip without a debugger a semihosting call faults). The firmware's EKF and network are the
  same code, so the replies are the same numbers; HIL campaigns fly this link (config ``firmware.campaign_link``).

A reply that is not complete within its request's deadline (``timeout_s``, however many bytes arrive
meanwhile) is :class:`HilTimeout`, a QEMU that exits or closes the link :class:`HilTargetDied`.

QEMU cannot outlive its host. It runs in a process group of its own with a watchdog (:data:`WATCHDOG_SCRIPT`) that
holds the read end of a pipe whose write end only the host holds: however the host ends (SIGKILL included), the
kernel closes that end, and the watchdog kills the whole group, the emulator and whatever it started (a wrapper
script's child, say). :meth:`QemuTarget.close` kills the group too. The emulator is ``qemu-system-arm`` on PATH, or
the executable ``TOWKITE_QEMU`` names (:data:`EMULATOR_ENV`, :func:`emulator`).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from towkite.embedded.protocol import (
    MSG_CALIB_REPLY,
    MSG_NACK,
    MSG_RESET_ACK,
    MSG_SHUTDOWN,
    MSG_STATS,
    MSG_STATS_REPLY,
    MSG_STEP_REPLY,
    NACK_BAD_CRC,
    STATE_DIM,
    HostCounters,
    StepReply,
    TargetStats,
    decode_calibration,
    decode_nack,
    decode_stats,
    decode_step_reply,
    encode_calibration,
    encode_frame,
    encode_reset,
    encode_step,
    take_frame,
)

__all__ = ["INSTALL_HINT", "LINKS", "SEMIHOST_PIPES", "SEMIHOST_EXIT_NO_PIPES", "MPS2_SYSCLK_HZ", "REPLY_POLL_S",
           "START_TIMEOUT_S", "ICOUNT_SHIFT_MAX", "EMULATOR_ENV", "WATCHDOG_SCRIPT", "HilError", "HilTimeout",
           "HilTargetDied", "ToolMissing", "require_tool", "emulator", "environment_check", "die_with_host",
           "QemuTarget"]

#: How to install the cross toolchain and the emulator (Debian/Ubuntu).
INSTALL_HINT = ("apt-get install --no-install-recommends gcc-arm-none-eabi libnewlib-arm-none-eabi "
                "qemu-system-arm")
#: Processor clock of QEMU's mps2-an385 (SysTick counts it) [Hz].
MPS2_SYSCLK_HZ = 25_000_000
#: A reply poll [s] long enough to keep an idle waiting core awake through one step (``QemuTarget.spin_s``);
#: the host round-trip benchmark uses it to measure the protocol's latency rather than a core's wake-up.
REPLY_POLL_S = 0.005
#: Time allowed for QEMU to open its serial port [s].
START_TIMEOUT_S = 10.0
#: Largest ``-icount shift`` taken (``firmware.icount_shift`` in [0, ICOUNT_SHIFT_MAX]; the schema's bound).
ICOUNT_SHIFT_MAX = 10
#: The serial links a target can be reached over (see the module docstring).
LINKS = ("uart", "semihost")
#: The named pipes of the semihosting link, host to target and target to host, as link_semihost.c opens them.
SEMIHOST_PIPES = ("h2t", "t2h")
#: Exit status of a semihosting-link image that found no pipes to open (link_semihost.c): run on the UART link.
SEMIHOST_EXIT_NO_PIPES = 2
#: Environment variable naming the emulator to run instead of ``qemu-system-arm`` on PATH: an executable's path, or
#: a name looked up on PATH. It takes QEMU's arguments (a wrapper script that runs QEMU, say).
EMULATOR_ENV = "TOWKITE_QEMU"
#: The watchdog of a target's process group (``sh -c``): it reads its standard input, the read end of a pipe whose
#: write end only the host holds, until the end of file, which comes when the host closes it or ends however it
#: ends, then kills its process group (itself, the emulator and the emulator's children). Nothing is ever written.
WATCHDOG_SCRIPT = "while read -r _; do :; done; kill -s KILL 0"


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


def emulator() -> str:
    """Path of the emulator: the executable :data:`EMULATOR_ENV` (``TOWKITE_QEMU``) names, else ``qemu-system-arm``.

    Raises
    ------
    ToolMissing
        If ``TOWKITE_QEMU`` names no executable (saying so), or, without it, ``qemu-system-arm`` is not on PATH.
    """
    name = os.environ.get(EMULATOR_ENV)
    if not name:
        return require_tool("qemu-system-arm")
    path = shutil.which(name)
    if path is None:
        raise ToolMissing(f"{EMULATOR_ENV}={name!r} names no executable: give the path of an emulator taking "
                          f"qemu-system-arm's arguments, or unset {EMULATOR_ENV} to run qemu-system-arm from PATH")
    return path


def environment_check() -> None:
    """Raise :class:`ToolMissing` naming the package to install if the toolchain or QEMU is absent."""
    for tool in ("arm-none-eabi-gcc", "arm-none-eabi-size"):
        require_tool(tool)
    emulator()


#: prctl(2) option: the signal a process receives when the thread that started it exits (Linux).
_PR_SET_PDEATHSIG = 1


def die_with_host() -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child receive SIGKILL when its host exits (Linux; None elsewhere).

    The child asks the kernel, by ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, to be killed when the thread that
    started it exits, however the host ends (SIGKILL included, when no ``finally`` runs); a host that died
    before the call is detected by the child's parent pid and the child kills itself. The libc function is
    looked up in the host, so the child only calls it. On other systems there is no such signal and the
    function returns None (the watchdog of QEMU's process group still ends it, see :class:`QemuTarget`). The
    signal reaches the direct child only: an emulator that runs QEMU as its own child is ended by the watchdog.
    If prctl refuses, the child raises OSError and ``Popen`` fails.
    """
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    host = os.getpid()

    def preexec() -> None:
        if prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(err)}")
        if os.getppid() != host:  # the host died between fork and prctl: no signal will come
            os.kill(os.getpid(), signal.SIGKILL)

    return preexec


class QemuTarget:
    """QEMU running one firmware ELF, reached over its serial link; a context manager.

    Parameters
    ----------
    elf : path
        Firmware image, built for ``link``.
    icount_shift : int
        ``-icount shift=N``: every instruction advances virtual time by 2^N ns (deterministic counts).
    timeout_s : float
        Deadline of one request [s]: its valid reply must be complete within ``timeout_s`` of sending it,
        however many bytes arrive meanwhile (retries included).
    spin_s : float
        How long a reply is polled for, without sleeping, before the blocking wait [s]; 0 disables it, in
        [0, timeout_s). On a virtual machine an idle core takes long to wake, and polling keeps the waiting
        core awake for the fraction of a millisecond a step takes; on a loaded machine the poll takes the core
        QEMU needs (config ``firmware.reply_poll_s``; the measurements:
        docs/measurements.md#2026-12-14-hil-replies-polling-against-blocking).
    start_timeout_s : float
        Time allowed for QEMU to open its socket, or the firmware its pipes [s].
    link : {"uart", "semihost"}
        The image's serial link (:data:`LINKS`): UART0 on a Unix socket, or semihosting on two named pipes. An
        image run on the other link is reported as such when it starts.

    Notes
    -----
    QEMU dies with its host: :meth:`close` (and leaving the ``with`` block) kills its process group and reaps it,
    and a host killed outright takes the group along, through the group's watchdog (see the module docstring), which
    outlives no process of the host. QEMU also receives SIGKILL when the thread that started it ends
    (:func:`die_with_host`), so a target is started by the thread that uses it for its whole life (the main thread,
    in the pipeline). A process the host forks without exec (``multiprocessing``'s fork) inherits the watchdog's
    pipe: the group then ends when the last of them does.
    """

    def __init__(self, elf: Path | str, *, icount_shift: int, timeout_s: float, spin_s: float,
                 start_timeout_s: float = START_TIMEOUT_S, link: str = "uart") -> None:
        if link not in LINKS:
            raise ValueError(f"link must be one of {LINKS}, got {link!r}")
        self.link = link
        self.elf = Path(elf)
        if not self.elf.is_file():
            raise FileNotFoundError(f"firmware image {self.elf} does not exist (build it with the 'firmware' rule)")
        if not 0 <= int(icount_shift) <= ICOUNT_SHIFT_MAX:
            raise ValueError(f"firmware.icount_shift = {icount_shift!r} must be in [0, {ICOUNT_SHIFT_MAX}]")
        self.icount_shift = int(icount_shift)
        self.timeout_s = float(timeout_s)
        self.start_timeout_s = float(start_timeout_s)
        if not 0.0 <= float(spin_s) < self.timeout_s:
            raise ValueError(f"spin_s must be in [0, timeout_s = {self.timeout_s}) s, got {spin_s!r}")
        self.spin_s = float(spin_s)
        self.qemu = emulator()
        self.proc: subprocess.Popen | None = None
        self._watchdog: subprocess.Popen | None = None  # leader of QEMU's process group, see the module docstring
        self._lifeline: int | None = None  # the host's end of the watchdog's pipe
        self.address: str | None = None  # path of the socket QEMU served UART0 on (removed once connected; UART link)
        self.sock: socket.socket | None = None
        self._pipes: tuple[int, int] | None = None  # semihosting link: (write to target, read from target) fds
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

    def command(self, address: str) -> list[str]:
        """The QEMU command line: UART0 served on the Unix socket ``address`` (a path), or unconnected on the
        semihosting link (whose pipes lie in QEMU's working directory)."""
        serial = f"unix:{address.replace(',', ',,')},server=on,wait=on" if self.link == "uart" else "null"
        return [self.qemu, "-M", "mps2-an385", "-display", "none", "-monitor", "none",
                "-semihosting-config", "enable=on,target=native", "-icount", f"shift={self.icount_shift}",
                "-serial", serial, "-kernel", str(self.elf.resolve())]

    @property
    def connected(self) -> bool:
        """Whether the link to the target is open."""
        return self.sock is not None or self._pipes is not None

    def __enter__(self) -> QemuTarget:
        try:
            self.start()
        except BaseException:
            self.close(graceful=False)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(graceful=exc_type is None)

    def start(self) -> None:
        """Start QEMU in a new temporary directory serving its link there (a socket or two pipes), and connect.

        The directory is removed once connected (the connection stays), so nothing is left behind however
        the host ends later. QEMU and its process group receive SIGKILL if this process ends without closing it
        (and QEMU if the thread calling ``start`` does).
        """
        folder = tempfile.mkdtemp(prefix="towkite-hil-")
        address = os.path.join(folder, "uart0")
        try:
            if self._stderr is not None:  # a target started again keeps no stale stderr file
                self._stderr.close()
            self._stderr = tempfile.TemporaryFile()
            if self.link == "semihost":
                for name in SEMIHOST_PIPES:
                    os.mkfifo(os.path.join(folder, name))
            group = self._start_watchdog()
            try:
                self.proc = subprocess.Popen(self.command(address), stdin=subprocess.DEVNULL, stdout=self._stderr,
                                             stderr=self._stderr, env=self.environment(),
                                             preexec_fn=die_with_host(), process_group=group, cwd=folder)
            except BaseException:
                self._stop_watchdog()
                raise
            self.address = address if self.link == "uart" else None
            deadline = time.monotonic() + self.start_timeout_s
            if self.link == "semihost":
                self._open_pipes(folder, deadline)
                return
            while time.monotonic() < deadline and self.proc.poll() is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    sock.settimeout(0.5)
                    sock.connect(address)
                except OSError:
                    sock.close()
                    time.sleep(0.02)
                    continue
                sock.settimeout(self.timeout_s)
                self.sock = sock
                self._rcvlowat = 1
                return
            last, code = self.stderr_text(), self.proc.poll()
            self._reap(kill=True)
            raise HilTargetDied(f"QEMU did not open its serial socket {address}{self._link_hint(code)}; "
                                f"stderr:\n{last}")
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    def _start_watchdog(self) -> int:
        """Start the watchdog of QEMU's process group (:data:`WATCHDOG_SCRIPT`) and return the group's id.

        The watchdog leads a new process group in the host's session (so QEMU can join it), reads the pipe whose
        write end only this process holds (non-inheritable: no other child gets it), and kills the group once the
        pipe closes. Started before QEMU, it covers a host that dies while QEMU starts.
        """
        self._stop_watchdog()
        read_end, self._lifeline = os.pipe()
        try:
            self._watchdog = subprocess.Popen(["/bin/sh", "-c", WATCHDOG_SCRIPT], stdin=read_end,
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, process_group=0)
        finally:
            os.close(read_end)
        return self._watchdog.pid

    def _stop_watchdog(self) -> None:
        """Kill QEMU's process group (whatever is left of it: the watchdog, a wrapper's children) and reap the
        watchdog."""
        if self._watchdog is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self._watchdog.pid, signal.SIGKILL)
            self._watchdog.wait()
            self._watchdog = None
        if self._lifeline is not None:
            with contextlib.suppress(OSError):
                os.close(self._lifeline)
            self._lifeline = None

    def _open_pipes(self, folder: str, deadline: float) -> None:
        """Connect to the semihosting link: our ends of the pipes, once the firmware has opened its own.

        The read end opens at once (non-blocking); the write end only once the firmware holds the pipe open for
        reading, which it does at boot (link_semihost.c), so a firmware that never does is an error by
        ``deadline``.
        """
        to_target, from_target = (os.path.join(folder, name) for name in SEMIHOST_PIPES)
        read_fd = os.open(from_target, os.O_RDONLY | os.O_NONBLOCK)
        while self.proc is not None and self.proc.poll() is None and time.monotonic() < deadline:
            try:
                write_fd = os.open(to_target, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:  # ENXIO: no reader yet
                time.sleep(0.005)
                continue
            self._pipes = (write_fd, read_fd)
            return
        os.close(read_fd)
        last, code = self.stderr_text(), self.proc.poll() if self.proc is not None else None
        self._reap(kill=True)
        state = "QEMU is still running" if code is None else f"QEMU exit code {code}"
        raise HilTargetDied(f"the firmware {self.elf} did not open its semihosting pipes within "
                            f"{self.start_timeout_s} s ({state}): is it a UART-link image? Semihosting-link images "
                            f"are built with LINK=semihost (firmware_semihost.elf); stderr:\n{last}")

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
        if self._pipes is not None:
            for fd in self._pipes:
                with contextlib.suppress(OSError):
                    os.close(fd)
            self._pipes = None
        if kill:  # the whole group at once: QEMU, a wrapper's children, the watchdog
            self._stop_watchdog()
        if self.proc is not None:
            if kill and self.proc.poll() is None:
                self.proc.kill()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self.proc = None
        self._stop_watchdog()

    def close(self, graceful: bool = True) -> TargetStats | None:
        """Stop the target: ask it to end QEMU (graceful), then kill what is left. Always reaps QEMU."""
        stats = None
        if graceful and self.proc is not None and self.connected and self.proc.poll() is None:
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
        assert self.connected, "target not started"
        try:
            if self._pipes is None:
                self.sock.sendall(data)
                return
            view = memoryview(data)
            while view:  # a frame is far below the pipe's capacity: one write, unless the firmware stopped reading
                sent = os.write(self._pipes[0], view)
                view = view[sent:]
        except OSError as e:
            raise self._died(f"sending failed ({e})") from e

    def _died(self, what: str) -> HilTargetDied:
        code = None
        if self.proc is not None:  # a broken link is usually QEMU exiting: give it a moment to report its status
            with contextlib.suppress(subprocess.TimeoutExpired):
                code = self.proc.wait(timeout=0.5)
        return HilTargetDied(f"{what}; QEMU exit code {code}{self._link_hint(code)}; stderr:\n{self.stderr_text()}")

    def _link_hint(self, code: int | None) -> str:
        """What an exit ``code`` says about the image's link ("" when nothing)."""
        if code == SEMIHOST_EXIT_NO_PIPES and self.link == "uart":
            return (f" (exit code {code}: {self.elf} is a semihosting-link image, built with LINK=semihost; run it "
                    "with link='semihost')")
        return ""

    def _poll(self, deadline: float) -> bytes | None:
        """Bytes that arrive within ``spin_s`` (and before ``deadline``), polled without sleeping; None if none did."""
        end = min(time.monotonic() + self.spin_s, deadline)
        self.sock.setblocking(False)  # a socket with a timeout would wait in poll() before each recv
        try:
            while time.monotonic() < end:
                try:
                    return self.sock.recv(4096)
                except BlockingIOError:
                    continue
            return None
        finally:
            self.sock.settimeout(self.timeout_s)

    def _wake_after(self, n_bytes: int) -> None:
        """Let a blocking wait return only once ``n_bytes`` (≥ 1) are readable (``SO_RCVLOWAT``).

        The firmware writes its reply a byte at a time and QEMU writes every byte to the socket as it comes, so
        without a low-water mark each byte of a step reply can wake the host. The mark holds for a blocking
        ``recv``, but the socket has a timeout, so Python polls before each ``recv``, and a Unix socket's poll
        ignores the mark: on the UART link the host still made about 8 ``recv`` calls per closed-loop step
        (cProfile over 2 runs × 70 s), not the two a TCP socket would give. The bytes, hence the replies, are the
        same. ``receive`` asks only for the bytes it needs before its next decision, so no frame waits for
        bytes that are not coming, and a closed link or a timeout is reported as before. Where the option
        cannot be set, nothing changes.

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

    def _timeout(self, context: str) -> HilError:
        """The error of a reply that did not complete before its deadline: the target, the deadline, the counts."""
        code = self.proc.poll() if self.proc is not None else None
        if code is not None:
            return self._died(f"no reply to {context}: QEMU exited")
        c = self.counters
        qemu = f"QEMU pid {self.proc.pid}, still running" if self.proc is not None else "no QEMU process"
        return HilTimeout(
            f"no valid reply to {context} from the firmware {self.elf} ({qemu}) within the request deadline of "
            f"{self.timeout_s} s (firmware.timeout_s); host counters so far: {c.sync_skipped} bytes skipped hunting "
            f"for a sync pair, {c.bad_header} bad headers, {c.bad_crc} bad CRCs; stderr:\n{self.stderr_text()}")

    def _fill(self, context: str, n_bytes: int, deadline: float) -> None:
        """Append what arrives to the receive buffer, waiting at most until ``deadline``.

        Parameters
        ----------
        context : str
            What the reply is for, named in a timeout or link error.
        n_bytes : int
            Bytes [B] the caller needs before it can decide anything; the wait returns once that many have
            arrived (fewer only when the link closes).
        deadline : float
            :func:`time.monotonic` time [s] by which the reply must be complete; past it, :class:`HilTimeout`.
        """
        if self._pipes is not None:
            self._fill_from_pipe(context, deadline)
            return
        assert self.sock is not None
        self._wake_after(max(1, int(n_bytes)))
        try:
            chunk = self._poll(deadline) if self.spin_s > 0 else None
            if chunk is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self._timeout(context)
                self.sock.settimeout(remaining)
                chunk = self.sock.recv(4096)
        except socket.timeout as e:
            raise self._timeout(context) from e
        except OSError as e:
            raise self._died(f"link broke waiting for {context} ({e})") from e
        if not chunk:
            raise self._died(f"QEMU closed the link waiting for {context}")
        self._buf += chunk

    def _fill_from_pipe(self, context: str, deadline: float) -> None:
        """:meth:`_fill` on the semihosting link: what the firmware has written, waited for until ``deadline``.

        The firmware writes a frame in one call, so one read takes a whole reply. With ``spin_s`` > 0 the pipe
        is polled that long without sleeping first, as on the socket.
        """
        read_fd = self._pipes[1]
        spin_end = min(time.monotonic() + self.spin_s, deadline)
        try:
            while True:
                now = time.monotonic()
                if now >= deadline:
                    raise self._timeout(context)
                if now >= spin_end and not select.select([read_fd], [], [], deadline - now)[0]:
                    raise self._timeout(context)
                try:
                    chunk = os.read(read_fd, 4096)  # the fd is non-blocking: nothing yet is BlockingIOError
                    break
                except BlockingIOError:
                    continue
        except OSError as e:
            raise self._died(f"link broke waiting for {context} ({e})") from e
        if not chunk:
            raise self._died(f"QEMU closed the link waiting for {context}")
        self._buf += chunk

    def receive(self, context: str, deadline: float | None = None) -> tuple[int, bytes]:
        """Next valid frame ``(type, payload)``; invalid frames are counted and skipped.

        Parameters
        ----------
        context : str
            What the reply is for, named in a timeout or link error.
        deadline : float, optional
            :func:`time.monotonic` time [s] by which a valid frame must have arrived (default: ``timeout_s`` from
            now). It bounds the whole wait: bytes that keep arriving without completing a valid frame do not
            extend it.

        Raises
        ------
        HilTimeout
            No valid frame before the deadline.
        HilTargetDied
            QEMU exited or closed the link.
        """
        while True:
            got = take_frame(self._buf, self.counters)
            if isinstance(got, tuple):
                return got
            if deadline is None:  # set at the first wait: a frame already buffered needs none
                deadline = time.monotonic() + self.timeout_s
            self._fill(context, got, deadline)

    def request(self, frame: bytes, expect: int, context: str, retries: int = 2) -> bytes:
        """Send ``frame`` and return the payload of the ``expect`` reply; a NACK for a bad CRC is retried.

        The request, retries included, has one deadline: ``timeout_s`` from the first send.
        """
        deadline = time.monotonic() + self.timeout_s
        for attempt in range(retries + 1):
            self.send_raw(frame)
            msg_type, payload = self.receive(context, deadline)
            if msg_type == expect:
                return payload
            if msg_type == MSG_NACK:
                self.counters.nacks += 1
                nack = decode_nack(payload)
                if nack.reason == NACK_BAD_CRC and attempt < retries:
                    self.counters.retries += 1
                    continue
                raise HilError(f"target rejected {context}: {nack.describe()}")
            raise HilError(f"unexpected reply type 0x{msg_type:02x} to {context}")
        raise HilError(f"{context}: no valid reply after {retries} retries")

    # -- messages -------------------------------------------------------------------------------
    def reset(self, x0: Sequence[float]) -> TargetStats:
        """Start a run: the firmware's filter at ``x0 = [θ, φ, ψ, E0, v0]``, u = u_prev = 0."""
        x0 = np.asarray(x0, dtype=float).reshape(STATE_DIM)
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be finite, got {x0.tolist()}")
        return decode_stats(self.request(encode_reset(x0), MSG_RESET_ACK, "reset"))

    def step(self, k: int, y: Sequence[float], control_now: bool) -> StepReply:
        """Process step ``k`` with measurement ``y`` on the target."""
        reply = decode_step_reply(self.request(encode_step(k, y, control_now), MSG_STEP_REPLY, f"step {k}"))
        if reply.k != k:
            raise HilError(f"reply to step {k} carries step {reply.k}")
        return reply

    def stats(self) -> TargetStats:
        """Error counters and stack high-water mark of the target."""
        return decode_stats(self.request(encode_frame(MSG_STATS), MSG_STATS_REPLY, "stats"))

    def calibrate(self, n: int = 20000) -> float:
        """SysTick ticks per instruction, from two loops of 2n and 4n instructions."""
        t1 = decode_calibration(self.request(encode_calibration(n), MSG_CALIB_REPLY, "calibration"))[1]
        t2 = decode_calibration(self.request(encode_calibration(2 * n), MSG_CALIB_REPLY, "calibration"))[1]
        return (t2 - t1) / (2.0 * n)

    def shutdown(self) -> TargetStats:
        """Ask the firmware to end QEMU (semihosting exit); returns its last counters."""
        return decode_stats(self.request(encode_frame(MSG_SHUTDOWN), MSG_STATS_REPLY, "shutdown"))

    def ticks_per_instruction_nominal(self) -> float:
        """SysTick ticks per instruction implied by the icount shift and the 25 MHz clock."""
        return MPS2_SYSCLK_HZ * 2.0**self.icount_shift / 1e9

"""The firmware under QEMU: protocol robustness, QEMU lifecycle, a short HIL closed loop, replay agreement.

The closed loops are the campaigns' own: :func:`towkite.sim.closed_loop.simulate_run` with the firmware's
:class:`~towkite.embedded.session.HilFeedback` or the host's :class:`~towkite.sim.closed_loop.HostFeedback` +
:class:`~towkite.policy.controller.NetworkController`. The firmware fixtures run twice: on [θ̂, φ̂, ψ̂] (x3) and on
[θ̂, φ̂, ψ̂, u_prev] (x3u, the deployed features).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import towkite
from towkite import paper
from towkite.embedded.agreement import replay_run, run_rows
from towkite.embedded.firmware import FirmwareBuildError, build_firmware, prepare_sources, semihost_images
from towkite.embedded.protocol import (
    MSG_NACK,
    MSG_STEP,
    NACK_OUT_OF_RANGE,
    STEP_Y_ABS_MAX_RAD,
    decode_nack,
    encode_step,
)
from towkite.embedded.qemu import INSTALL_HINT, REPLY_POLL_S, HilError, HilTargetDied, HilTimeout, QemuTarget
from towkite.embedded.session import HilSession, HilSettings, replay
from towkite.embedded.targets import meets_targets
from towkite.embedded.timing import (
    SLACK_PERIOD_MS,
    TIMING_FIGURES,
    TIMING_MEASURED_KEYS,
    TIMING_TARGETS_MS,
    measure_timing,
)
from towkite.model import KiteModel
from towkite.paper import EKF as PAPER_EKF
from towkite.policy.controller import NetworkController
from towkite.policy.network import folded_layers, random_weights
from towkite.sim.closed_loop import HostFeedback, LoopTiming, initial_estimate, simulate_run
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.ekf import KiteEKF

pytestmark = [pytest.mark.slow,  # the cross compiler and QEMU
              pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None or shutil.which("qemu-system-arm") is None,
                                 reason=f"cross toolchain or QEMU missing ({INSTALL_HINT})")]

FIRMWARE_SRC = Path(__file__).resolve().parents[1] / "firmware"
#: The sessions of these tests: the configs' icount shift, timeout and chip (89 MHz, 1.25 cycles per instruction),
#: replies polled (test_polled_and_blocking_replies_give_the_same_closed_loop compares with a blocking wait).
SETTINGS = HilSettings(icount_shift=6, timeout_s=5.0, spin_s=REPLY_POLL_S, clock_hz=paper.CLOCK_HZ, cpi=1.25)
X_HAT0 = np.array([0.56, 0.14, 0.32, 5.0, 10.0])
#: The smoke config's draw boxes (config/smoke.yaml ``draws``).
BOXES = DrawBoxes(E0=(4.0, 6.0), v_m=(8.0, 12.0), v_A=(0.0, 1.0), v_f=(0.05, 0.15), v_off=(0.0, 2 * np.pi),
                  theta0=(0.5, 0.7), phi0=(-0.3, 0.3), psi0=(-1.0, 1.0))
META = {"campaign": "test_hil", "eta": 0.0, "controller": "nn"}


def draw_and_estimate(run: int):
    draw = draw_run(7, "test_hil", run, BOXES)
    return draw, initial_estimate(draw, PAPER_EKF["P0"], 5.0, 10.0)


def host_run(weights, draw, x0_hat, steps: int, every: int):
    """The host twin of a HIL run: float64 EKF + network, same draw."""
    model = KiteModel()
    fb = HostFeedback(KiteEKF(model, PAPER_EKF["t_e"], PAPER_EKF["Q"], PAPER_EKF["R"], PAPER_EKF["P0"], x0_hat),
                      NetworkController(weights))
    return simulate_run(model, draw, fb, LoopTiming(PAPER_EKF["t_e"], steps, every), 0.01, 10, META)


@pytest.fixture(scope="module", params=[False, True], ids=["x3", "x3u"])
def weights(request):
    return random_weights(with_u_prev=request.param, seed=3)


@pytest.fixture(scope="module")
def elfs(tmp_path_factory, weights):
    root = tmp_path_factory.mktemp("hil")
    gen = prepare_sources(root, weights, PAPER_EKF)
    return {nn: build_firmware(FIRMWARE_SRC, gen, root / "build", nn=nn, stack_reserve=4096, jobs=2)
            for nn in ("float", "q15")}


@pytest.fixture(scope="module")
def semihost_elfs(tmp_path_factory, weights, elfs):
    """The semihosting-link twins of ``elfs`` (LINK=semihost), as the firmware rule builds and checks them."""
    root = tmp_path_factory.mktemp("hil_semihost")
    gen = prepare_sources(root, weights, PAPER_EKF)
    twins = {nn: root / "build" / f"{Path(elf).stem}_semihost.elf" for nn, elf in elfs.items()}
    semihost_images(source_dir=FIRMWARE_SRC, gen_dir=gen, images={nn: (elfs[nn], twins[nn]) for nn in elfs},
                    stack_reserve=4096, settings=SETTINGS, check_steps=10, ekf={"E0_init": 5.0, "v0_init": 10.0})
    return twins


@pytest.fixture(scope="module")
def session(elfs):
    with SETTINGS.session(elfs["float"]) as s:
        yield s


def test_corrupted_frame_is_rejected_counted_and_not_acted_on(session):
    t = session.target
    t.reset(X_HAT0)
    good = encode_step(0, [0.55, 0.15], True)
    bad = bytearray(good)
    bad[8] ^= 0x40  # a payload byte of y_theta
    t.send_raw(bytes(bad))
    msg_type, payload = t.receive("corrupted step 0")
    assert msg_type == 0xEE and payload[0] == 1  # NACK: bad CRC
    assert t.stats().err_crc == 1
    r = t.step(0, [0.55, 0.15], True)  # the step is still step 0: the bad frame changed nothing
    t.reset(X_HAT0)
    r_clean = t.step(0, [0.55, 0.15], True)
    np.testing.assert_array_equal(r.x_hat, r_clean.x_hat)
    assert r.u == r_clean.u and r.err_crc == 1
    # a wrong length for the type is a header error, also answered with a NACK
    t.send_raw(b"\xA5\x5A" + bytes([MSG_STEP, 3]) + b"\x00" * 5)
    assert t.receive("bad header")[0] == 0xEE
    assert t.stats().err_header == 1


def test_host_rejects_a_corrupted_reply(session):
    t = session.target
    t.reset(X_HAT0)
    reply = t.step(0, [0.55, 0.15], False)
    frame = bytearray(b"\xA5\x5A\x81\x35" + b"\x00" * 53 + b"\x00\x00")
    t._buf[:0] = frame  # a damaged reply ahead of the real one
    t.send_raw(encode_step(0, [0.55, 0.15], False))  # repeat: resent unchanged
    bad_before = t.counters.bad_crc
    msg_type, payload = t.receive("repeat of step 0")
    assert msg_type == 0x81 and t.counters.bad_crc == bad_before + 1
    k, status, u = struct.unpack_from("<IBf", payload)
    assert k == 0 and status == 1 and u == reply.u


def test_out_of_sequence_step_is_refused(session):
    t = session.target
    t.reset(X_HAT0)
    t.step(0, [0.55, 0.15], True)
    with pytest.raises(HilError, match="out of sequence"):
        t.step(5, [0.55, 0.15], True)


def test_timeout_names_the_step(session):
    t = session.target
    old = t.timeout_s
    t.sock.settimeout(0.3)
    t.timeout_s = 0.3
    try:
        t.send_raw(b"\xA5\x5A\x01\x0D\x07\x00")  # half a STEP frame: the target waits for the rest
        with pytest.raises(HilTimeout, match="step 7"):
            t.receive("step 7")
        t.send_raw(b"\x00" * 13)  # complete it (bad CRC) so the link is in sync again
        assert t.receive("resync")[0] == 0xEE
    finally:
        t.timeout_s = old
        t.sock.settimeout(old)


def test_dead_qemu_is_detected_and_reaped(elfs):
    s = SETTINGS.session(elfs["float"])
    with pytest.raises(HilTargetDied, match="QEMU"):
        with s:
            proc = s.target.proc
            proc.kill()
            proc.wait()
            s.target.reset(X_HAT0)
    assert s.target.proc is None and proc.poll() is not None


@pytest.mark.parametrize("nn", ["float", "q15"])
def test_semihosting_link_flies_the_uart_links_closed_loop(elfs, semihost_elfs, nn):
    """The HIL campaigns' link: a closed loop over semihosting pipes gives the UART link's table (every input and
    estimate to the bit, and the network's time: both count the same code from the same restart of SysTick), and the
    same table again."""
    draw, x0_hat = draw_and_estimate(2)
    timing = LoopTiming(PAPER_EKF["t_e"], 45, 3)

    def fly(elf, link):
        with SETTINGS.session(elf, link=link) as s:
            assert s.target.link == link and s.target.connected
            return simulate_run(KiteModel(), draw, s.feedback(x0_hat), timing, 0.01, 10, META)

    uart, semihost = fly(elfs[nn], "uart"), fly(semihost_elfs[nn], "semihost")
    pd.testing.assert_frame_equal(uart, semihost, check_exact=True)
    assert (semihost.loc[semihost["ctrl"], "solve_s"] > 0).all()
    pd.testing.assert_frame_equal(semihost, fly(semihost_elfs[nn], "semihost"), check_exact=True)


def test_an_image_run_on_the_wrong_link_is_named(elfs, semihost_elfs):
    """A UART image started on the semihosting link never opens its pipes; a semihosting image on the UART link
    finds none and exits: both errors say which link the image needs."""
    with pytest.raises(HilTargetDied, match=r"did not open its semihosting pipes.*LINK=semihost"):
        with QemuTarget(elfs["float"], icount_shift=6, timeout_s=5.0, spin_s=0.0, start_timeout_s=1.0,
                        link="semihost"):
            pass
    with pytest.raises(HilTargetDied, match=r"semihosting-link image.*link='semihost'"):
        with SETTINGS.session(semihost_elfs["float"]) as s:
            s.target.reset(X_HAT0)
    with pytest.raises(ValueError, match="link must be one of"):
        QemuTarget(elfs["float"], icount_shift=6, timeout_s=5.0, spin_s=0.0, link="spi")


def test_semihosting_link_times_out_and_detects_a_dead_qemu(semihost_elfs):
    """On the pipes as on the socket: half a frame times out naming the request, and a killed QEMU is reported
    and reaped; a corrupted frame is refused with a NACK."""
    with QemuTarget(semihost_elfs["float"], icount_shift=6, timeout_s=0.3, spin_s=0.0, link="semihost") as t:
        t.reset(X_HAT0)
        good = encode_step(0, [0.55, 0.15], True)
        t.send_raw(good[:6])
        with pytest.raises(HilTimeout, match="step 0"):
            t.receive("step 0")
        t.send_raw(good[6:-1] + bytes([good[-1] ^ 0xFF]))  # the rest, with a wrong CRC byte
        assert t.receive("bad CRC")[0] == MSG_NACK
        assert t.step(0, [0.55, 0.15], True).k == 0
        proc = t.proc
        proc.kill()
        proc.wait()
        with pytest.raises(HilTargetDied, match="QEMU"):
            t.step(1, [0.55, 0.15], True)
    assert t.proc is None and not t.connected


def test_a_twin_that_answers_differently_fails_the_build(tmp_path, elfs):
    """The firmware rule's check: a semihosting image checked against the UART image of another network fails."""
    gen = prepare_sources(tmp_path, random_weights(with_u_prev=False, seed=11), PAPER_EKF)
    with pytest.raises(FirmwareBuildError, match="must carry the same numbers"):
        semihost_images(source_dir=FIRMWARE_SRC, gen_dir=gen,
                        images={"float": (elfs["float"], tmp_path / "build" / "other_semihost.elf")},
                        stack_reserve=4096, settings=SETTINGS, check_steps=3, ekf={"E0_init": 5.0, "v0_init": 10.0})


def test_the_tick_counts_do_not_depend_on_the_hosts_pace_nor_on_the_link(elfs, semihost_elfs):
    """The firmware restarts SysTick once a frame is decoded, so a frame's counts start there, not from however long
    the core slept waiting for its bytes (under QEMU the host's time): the same measurements replayed
    with the host pausing 0-2 ms at random before each step give every step's EKF, network and frame counts to the
    tick, and the semihosting twin the same EKF and network counts."""
    import random

    rng = np.random.default_rng(5)
    y = np.stack([0.55 + 0.05 * rng.standard_normal(40), 0.1 + 0.05 * rng.standard_normal(40)], axis=1)
    ctrl = np.arange(40) % 3 == 0
    x0 = [0.55, 0.1, 0.3, 5.0, 10.0]
    pause = random.Random(7)

    def counts(elf, link, paced):
        with SETTINGS.session(elf, link=link) as s:
            if paced:
                step = s.target.step

                def slow_step(*args, **kwargs):
                    time.sleep(pause.random() * 0.002)
                    return step(*args, **kwargs)

                s.target.step = slow_step
            return replay(s, x0, y, ctrl)

    for nn, elf in elfs.items():
        steady, paced = counts(elf, "uart", False), counts(elf, "uart", True)
        twin = counts(semihost_elfs[nn], "semihost", True)
        for key in ("ticks_ekf", "ticks_nn", "ticks_frame"):
            np.testing.assert_array_equal(paced[key], steady[key], err_msg=f"{nn} {key}")
        for key in ("ticks_ekf", "ticks_nn"):
            np.testing.assert_array_equal(twin[key], steady[key], err_msg=f"{nn} twin {key}")
        assert (steady["ticks_ekf"] > 0).all() and (steady["ticks_nn"][ctrl] > 0).all()


def test_link_benchmark_flies_both_links_and_finds_the_same_loop(tmp_path):
    """``make bench``'s HIL link benchmark: the same runs on both links, alternating; the JSON records both and
    whether the tables agree (they must: the tool fails otherwise)."""
    import json

    from towkite.tools.bench_hil import main as bench_hil

    out = tmp_path / "hil_link.json"
    smoke = Path(__file__).resolve().parents[1] / "config" / "smoke.yaml"
    bench_hil(["--config", str(smoke), "--out", str(out), "--runs", "2", "--duration", "1.5"])
    result = json.loads(out.read_text())
    assert result["tables_agree_but_timing"] is True
    assert result["settings"]["steps_per_run"] == 30 and result["settings"]["runs_per_link"] == 2
    for link in ("uart", "semihost"):
        figures = result["links"][link]
        assert len(figures["run_wall_s"]) == 2 and min(figures["run_wall_s"]) > 0 and figures["cpu_per_step_us"] > 0
    assert result["wall_ratio_uart_over_semihost"] == pytest.approx(
        result["links"]["uart"]["wall_per_step_us"] / result["links"]["semihost"]["wall_per_step_us"])


def _listening(address: str) -> bool:
    """Whether something accepts connections on the Unix socket ``address``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.5)
        try:
            sock.connect(address)
        except OSError:
            return False
    return True


def _child_subreaper(on: bool) -> None:
    """Make this process adopt its orphaned descendants (Linux ``PR_SET_CHILD_SUBREAPER``), so that the test
    can wait for an orphaned QEMU itself and leaves no zombie behind."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    assert libc.prctl(36, 1 if on else 0, 0, 0, 0) == 0, os.strerror(ctypes.get_errno())


def _wait_exit(pid: int, timeout_s: float) -> int | None:
    """Wait status of the adopted process ``pid`` once it has exited within ``timeout_s``, else None."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return status
        time.sleep(0.05)
    return None


def _package_pythonpath() -> str:
    """PYTHONPATH for a host process: the towkite the tests import, then the caller's path."""
    return os.pathsep.join([str(Path(towkite.__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])


def _sigkilled_host(script: str, elf: Path, env: dict, started):
    """Run ``script`` on ``elf`` as a host process, hand the first line it prints to ``started`` (which checks it
    and returns what the test needs), SIGKILL the host and reap it; returns ``started``'s result."""
    host = subprocess.Popen([sys.executable, "-c", script, str(elf)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        line = host.stdout.readline()  # QEMU's start is bounded by START_TIMEOUT_S
        assert line, f"the host process printed nothing (exit code {host.poll()})"
        result = started(line)
        os.kill(host.pid, signal.SIGKILL)
        host.wait(timeout=10)
        return result
    finally:
        if host.poll() is None:
            host.kill()
            host.wait()


#: A host process that starts QEMU on ``argv[1]``, prints QEMU's pid and socket path, and waits to be killed.
_HOST_SCRIPT = """
import sys, time
from towkite.embedded.qemu import QemuTarget
t = QemuTarget(sys.argv[1], icount_shift=6, timeout_s=5.0, spin_s=0.0)
t.start()
print(t.proc.pid, t.address, flush=True)
time.sleep(120)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="QEMU's death with its host uses Linux prctl")
def test_qemu_dies_with_its_host_and_a_normal_close_reaps_it(elfs):
    """SIGKILL of the host (the HIL job) must not leave QEMU running or its socket behind; a normal close
    reaps QEMU (no zombie left)."""
    env = {**os.environ, "PYTHONPATH": _package_pythonpath()}
    _child_subreaper(True)
    qemu_pid = watchdog = None
    try:

        def started(line):
            pid_text, address = line.split()
            watchdog = os.getpgid(int(pid_text))  # the leader of QEMU's process group
            assert watchdog not in (os.getpgrp(), int(pid_text)), "QEMU does not run in a group of its own"
            assert not os.path.exists(address), f"the socket {address} outlived the connection to it"
            return int(pid_text), watchdog, address

        qemu_pid, watchdog, address = _sigkilled_host(_HOST_SCRIPT, elfs["float"], env, started)
        status = _wait_exit(qemu_pid, 5.0)  # QEMU is an orphan now, adopted by this process
        assert status is not None, f"QEMU (pid {qemu_pid}) outlived its SIGKILLed host by 5 s"
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status
        assert _wait_exit(watchdog, 5.0) is not None, f"the watchdog (pid {watchdog}) outlived its host by 5 s"
        assert not _listening(address), f"something still listens on QEMU's socket {address}"
        qemu_pid = watchdog = None
    finally:
        if qemu_pid is not None:  # the orphan this test made
            with contextlib.suppress(ProcessLookupError):
                os.kill(qemu_pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(qemu_pid, 0)
        if watchdog is not None:  # adopted too: reaped, not left a zombie
            with contextlib.suppress(ChildProcessError):
                _wait_exit(watchdog, 5.0)
        _child_subreaper(False)
    with QemuTarget(elfs["float"], icount_shift=6, timeout_s=5.0, spin_s=0.0) as t:
        pid = t.proc.pid
        t.reset(X_HAT0)
    assert t.proc is None and not Path(f"/proc/{pid}").exists()


#: A host process that starts QEMU on ``argv[1]`` and prints the pid and process group of the emulator it started.
_GROUP_HOST_SCRIPT = """
import os, sys, time
from towkite.embedded.qemu import QemuTarget
t = QemuTarget(sys.argv[1], icount_shift=6, timeout_s=5.0, spin_s=0.0)
t.start()
print(t.proc.pid, os.getpgid(t.proc.pid), flush=True)
time.sleep(120)
"""
#: An emulator that runs the real one as its child, not by exec (as a wrapper script or a sandbox may), with a marker.
_WRAPPER_SCRIPT = """#!/bin/bash
"$TOWKITE_TEST_REAL_QEMU" "$@" -name "$TOWKITE_TEST_MARKER"
status=$?
exit $status
"""


def _processes_of(marker: str, group: int | None) -> list[int]:
    """Live (not zombie) processes whose command line holds ``marker`` or that belong to process group ``group``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if stat[0] != "Z" and (marker.encode() in cmdline or (group is not None and int(stat[3]) == group)):
            found.append(int(entry.name))
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_qemu_behind_a_wrapper_dies_with_its_sigkilled_host(tmp_path, elfs, monkeypatch):
    """An emulator that runs QEMU as its child (a wrapper script, TOWKITE_QEMU) ends with its host, the real QEMU
    included: SIGKILL of the host leaves no process of QEMU's group and none with the wrapper's marker within 5 s;
    a normal close leaves none either."""
    marker = f"towkite-test-{os.getpid()}-{time.monotonic_ns()}"
    wrapper_dir = tmp_path / "bin"
    wrapper_dir.mkdir()
    wrapper = wrapper_dir / "qemu-system-arm"  # the name too: an emulator found on PATH is wrapped as well
    wrapper.write_text(_WRAPPER_SCRIPT)
    wrapper.chmod(0o755)
    env = {**os.environ, "TOWKITE_QEMU": str(wrapper), "TOWKITE_TEST_REAL_QEMU": shutil.which("qemu-system-arm"),
           "TOWKITE_TEST_MARKER": marker, "PATH": f"{wrapper_dir}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": _package_pythonpath()}
    group = None
    try:

        def started(line):
            _pid, group = (int(v) for v in line.split())
            assert _processes_of(marker, None), "the wrapper's QEMU is not running"
            return None if group == os.getpgrp() else group  # in the test's own group: look for the marker only

        group = _sigkilled_host(_GROUP_HOST_SCRIPT, elfs["float"], env, started)
        end = time.monotonic() + 5.0
        while _processes_of(marker, group) and time.monotonic() < end:
            time.sleep(0.05)
        left = _processes_of(marker, group)
        assert not left, f"processes {left} of QEMU (group {group}) outlived their SIGKILLed host by 5 s"
        from towkite.embedded.qemu import EMULATOR_ENV, emulator

        assert EMULATOR_ENV == "TOWKITE_QEMU"
        for name, value in env.items():
            if name.startswith("TOWKITE_"):
                monkeypatch.setenv(name, value)
        assert emulator() == str(wrapper)
        with QemuTarget(elfs["float"], icount_shift=6, timeout_s=5.0, spin_s=0.0) as t:
            t.reset(X_HAT0)
            assert _processes_of(marker, None)
        assert not _processes_of(marker, None), "a normal close left the wrapper's QEMU running"
    finally:
        for pid in _processes_of(marker, None):  # what this test started and left behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_short_hil_closed_loop_and_replay_agree_with_host(session, weights):
    """3 s of kite time in closed loop through the firmware; then the host run of the same draw replayed
    open loop on the firmware, within the agreement targets (|Δu| ≤ 1e-3, |Δx̂| ≤ 1e-4)."""
    steps, every = 60, 3
    draw, x0_hat = draw_and_estimate(0)
    fb = session.feedback(x0_hat)
    hil = simulate_run(KiteModel(), draw, fb, LoopTiming(PAPER_EKF["t_e"], steps, every), 0.01, 10, META)
    assert np.all(np.isfinite(hil[["theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat"]].to_numpy()))
    assert np.all(np.abs(hil["u"]) <= 10.0)
    assert (hil.loc[hil["ctrl"], "status"] == "ok").all() and (hil.loc[~hil["ctrl"], "status"] == "").all()
    assert (hil.loc[hil["ctrl"], "solve_s"] > 0).all()
    assert max(fb.round_trip_s) < 1.0
    host = host_run(weights, draw, x0_hat, steps, every)
    agree = replay_run(session, run_rows(host, 0), x0_hat)
    assert agree["max_abs_du"] <= 1e-3, agree
    assert agree["max_abs_dx"] <= 1e-4, agree
    stats = session.target.stats()
    assert 0 < stats.stack_high_water < stats.stack_reserve


def test_polled_and_blocking_replies_give_the_same_closed_loop(session, elfs):
    """The reply wait polls for ``spin_s`` before blocking (a latency measure, see QemuTarget): with the poll
    off (spin_s = 0) the same 1.5 s closed loop gives the same table; a poll as long as the timeout is refused."""
    draw, x0_hat = draw_and_estimate(1)
    timing = LoopTiming(PAPER_EKF["t_e"], 30, 3)
    polled = simulate_run(KiteModel(), draw, session.feedback(x0_hat), timing, 0.01, 10, META)
    with dataclasses.replace(SETTINGS, spin_s=0.0).session(elfs["float"]) as blocking_session:
        blocking = simulate_run(KiteModel(), draw, blocking_session.feedback(x0_hat), timing, 0.01, 10, META)
    pd.testing.assert_frame_equal(polled.drop(columns="solve_s"), blocking.drop(columns="solve_s"))
    with pytest.raises(ValueError, match="spin_s"):
        HilSession(elfs["float"], icount_shift=6, timeout_s=1.0, spin_s=1.0, clock_hz=paper.CLOCK_HZ, cpi=1.25)


def test_fixed_point_firmware_runs_near_the_float_network(elfs, weights):
    draw, x0_hat = draw_and_estimate(1)
    with SETTINGS.session(elfs["q15"]) as s:
        fb = s.feedback(x0_hat)
        hil = simulate_run(KiteModel(), draw, fb, LoopTiming(PAPER_EKF["t_e"], 20, 1), 0.01, 10, META)
        assert s.target.stats().nn_fixed
        agree = replay_run(s, run_rows(host_run(weights, draw, x0_hat, 20, 1), draw.run), x0_hat)
    assert np.all(np.isfinite(hil["u"]))
    assert 0 < fb.replies[0].ticks_nn < fb.replies[0].ticks_ekf
    assert agree["max_abs_du"] <= 0.05, agree


def test_replay_run_compares_a_recorded_table_row_by_row(session):
    """The agreement of rule hil_agreement on a tiny campaign table: identical for the firmware's own run."""
    draw, x0_hat = draw_and_estimate(4)
    fb = session.feedback(x0_hat)
    table = simulate_run(KiteModel(), draw, fb, LoopTiming(PAPER_EKF["t_e"], 12, 3), 0.01, 10, META)
    table = table.iloc[::-1].copy()  # run_rows puts the rows back in time order
    r = replay_run(session, run_rows(table, 4), x0_hat)
    assert r["steps"] == 12 and r["max_abs_du"] == 0.0 and r["max_abs_dx"] == 0.0
    table.loc[np.isclose(table["t"], 0.25), "v0_hat"] += 1e-3
    r = replay_run(session, run_rows(table, 4), x0_hat)
    assert r["argmax_dx_state"] == "v0_hat" and r["max_abs_dx"] == pytest.approx(1e-3, rel=1e-3)
    assert r["max_abs_dx_angles"] == 0.0
    with pytest.raises(ValueError, match="run 5"):
        run_rows(table, 5)


def test_network_nan_is_answered_with_nack_bad_value(session, weights):
    """A finite but huge estimate overflows the float network to NaN: the target NACKs (non-finite value),
    counts it, and does not act; the next run is unaffected."""
    t = session.target
    W0 = folded_layers(weights)[0][0]
    j = next(j for j in range(W0.shape[0]) if min(abs(W0[j, 0]), abs(W0[j, 1])) > 2.5)
    big = 3e38
    before = t.stats().err_value
    t.reset([big, -np.sign(W0[j, 0] * W0[j, 1]) * big, 0.3, 5.0, 10.0])
    with pytest.raises(HilError, match="non-finite value"):
        t.step(0, [0.6, 0.1], True)
    assert t.stats().err_value == before + 1
    t.reset(X_HAT0)
    assert np.isfinite(t.step(0, [0.6, 0.1], True).u)


def test_out_of_range_measurement_is_refused_and_the_run_continues_bit_for_bit(session):
    """y = 1e30 rad is finite but no angle: mid-run the target answers NACK_OUT_OF_RANGE, counts it, leaves its
    state untouched, and the run continues as if the frame had never come (u, u_prev, x̂ bit for bit)."""
    t = session.target
    ys = np.column_stack([0.55 + 0.01 * np.arange(9), 0.15 - 0.02 * np.arange(9)])

    def run(bad: dict[int, list[float]]):
        t.reset(X_HAT0)
        out = []
        for k, y in enumerate(ys):
            if k in bad:
                t.send_raw(encode_step(k, bad[k], k % 3 == 0))
                msg_type, payload = t.receive(f"bad step {k}")
                assert msg_type == MSG_NACK, hex(msg_type)
                nack = decode_nack(payload)
                assert (nack.reason, nack.type) == (NACK_OUT_OF_RANGE, MSG_STEP), nack
                with pytest.raises(HilError, match=r"measurement out of range \(\|y\| > 1000 rad\)"):
                    t.step(k, bad[k], k % 3 == 0)
            r = t.step(k, y, k % 3 == 0)
            out.append((r.u, r.u_prev, r.x_hat))
        return out

    clean = run({})
    before = t.stats().err_value
    dirty = run({4: [1e30, ys[4, 1]], 6: [ys[6, 0], -(STEP_Y_ABS_MAX_RAD + 1.0)]})
    assert t.stats().err_value == before + 4  # two bad frames, each sent raw and through step()
    for k, (a, b) in enumerate(zip(clean, dirty)):
        assert a[0] == b[0] and a[1] == b[1], k
        np.testing.assert_array_equal(a[2], b[2], err_msg=f"step {k}")
    # the bound itself is a measurement, the next float32 above it is not
    above = float(np.nextafter(np.float32(STEP_Y_ABS_MAX_RAD), np.float32(np.inf)))
    t.reset(X_HAT0)
    with pytest.raises(HilError, match="out of range"):
        t.step(0, [0.55, -above], False)
    assert t.step(0, [STEP_Y_ABS_MAX_RAD, -STEP_Y_ABS_MAX_RAD], False).k == 0


def test_timing_slack_is_at_50_ms_and_targets_are_checked(elfs):
    y = np.column_stack([0.6 + 0.01 * np.arange(6), 0.1 - 0.01 * np.arange(6)])
    timing = measure_timing(elfs["float"], elfs["q15"], y, X_HAT0, control_every=1,
                            settings=dataclasses.replace(SETTINGS, clock_hz=50e6, cpi=2.0))
    assert timing["slack_period_ms"] == SLACK_PERIOD_MS == 50.0
    assert set(TIMING_FIGURES) <= set(timing)  # what firmware_summary requires of timing.json
    busy = timing["ekf_ms_at_clock"] + timing["nn_ms_at_clock"] + timing["frame_ms_at_clock"]
    assert timing["slack_ms_at_50ms"] == pytest.approx(50.0 - busy)
    assert timing["nn_ms_at_clock"] == pytest.approx(timing["nn_instructions"] * 2.0 / 50e6 * 1e3, rel=1e-3)
    met = meets_targets(timing, TIMING_TARGETS_MS, "timing.json", keys=TIMING_MEASURED_KEYS)
    assert set(met) == {"ekf_ms", "nn_ms", "nnq_ms"} and all(isinstance(v, bool) for v in met.values())
    assert timing["clock_mhz"] == 50.0 and timing["clock_hz"] == 50e6  # the clock the *_ms_at_clock times are at
    assert not [k for k in timing if "MHz" in k], "a key names a clock the times were not computed at"


def test_a_missed_deadline_at_the_configured_clock_fails_the_timing_rule(tmp_path, elfs, weights):
    """With firmware.clock_mhz = 1 the EKF, network and frame handling take longer than the 50 ms period: rule
    firmware_timing fails naming the key, the slack, the period and the clock to set, not a warning and rc 0."""
    import yaml

    from towkite.artifacts import write_json_atomic
    from towkite.embedded.timing import firmware_timing

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "smoke.yaml").read_text())
    write_json_atomic(weights, tmp_path / "weights.json")
    slow = dataclasses.replace(SETTINGS, spin_s=0.0, clock_hz=1e6)
    with pytest.raises(ValueError, match=r"(?s)the float image misses its real-time deadline at firmware\.clock_mhz "
                                         r"= 1: .*slack \(slack_ms_at_50ms\) of -\d+(\.\d+)? ms against the 50 ms "
                                         r"period\. Set firmware\.clock_mhz to at least \d"):
        firmware_timing(elf=elfs["float"], elf_q=elfs["q15"], weights=tmp_path / "weights.json", settings=slow,
                        steps=10, kite=cfg["kite"], ekf=cfg["ekf"], sim=cfg["sim"], seed=int(cfg["seed"]),
                        draws=cfg["draws"], timing_artifact="timing.json", bench_artifact="round_trip.json")


def test_hil_campaigns_wait_for_replies_as_configured(monkeypatch):
    """``firmware.reply_poll_s`` reaches the HIL session of a campaign (0 in both configs: pipeline jobs share the
    cores, and a polling host takes the core QEMU needs); a value outside [0, timeout_s) names the key. The
    session's settings are :meth:`HilSettings.from_config`'s, and a missing key is named with its section."""
    import pathlib

    import yaml

    import towkite.embedded.session
    from towkite.campaign import simulate_shard

    seen = {}

    class Recorder:
        def __init__(self, elf, **kwargs):
            seen.update(kwargs)
            raise RuntimeError("recorded")

    monkeypatch.setattr(towkite.embedded.session, "HilSession", Recorder)
    root = pathlib.Path(__file__).resolve().parents[1]
    for name in ("config.yaml", "smoke.yaml"):
        cfg = yaml.safe_load((root / "config" / name).read_text())
        assert cfg["firmware"]["reply_poll_s"] == 0.0
        cfg["firmware"]["reply_poll_s"] = 0.002
        with pytest.raises(RuntimeError, match="recorded"):
            simulate_shard(cfg, "hil_nn_eta_tc150", 0, elf="fw.elf", backoff=1.0)
        assert seen["spin_s"] == 0.002
        expected = {**dataclasses.asdict(HilSettings.from_config(cfg["firmware"])), "link": "semihost"}
        assert cfg["firmware"]["campaign_link"] == "semihost"
        assert seen == expected  # the campaign's session is the one of HilSettings.from_config, on its link
        cfg["firmware"]["reply_poll_s"] = cfg["firmware"]["timeout_s"]
        with pytest.raises(ValueError, match=r"firmware\.reply_poll_s"):
            simulate_shard(cfg, "hil_nn_eta_tc150", 0, elf="fw.elf", backoff=1.0)
        cfg["firmware"]["reply_poll_s"] = 0.0
        del cfg["firmware"]["cpi_assumed"]
        with pytest.raises(KeyError, match=r"firmware\.cpi_assumed"):
            simulate_shard(cfg, "hil_nn_eta_tc150", 0, elf="fw.elf", backoff=1.0)

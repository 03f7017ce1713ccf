"""The firmware under QEMU: protocol robustness, QEMU lifecycle, a short HIL closed loop, replay agreement."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest

from towkite.codegen import random_weights
from towkite.firmware_build import PAPER_EKF, build_firmware, prepare_sources
from towkite.hil import (INSTALL_HINT, MSG_STEP, HilError, HilSession, HilTargetDied, HilTimeout,
                         ReferenceFeedback, encode_step, minimal_closed_loop, replay, replay_agreement)
from towkite.model import KiteModel

pytestmark = pytest.mark.skipif(
    shutil.which("arm-none-eabi-gcc") is None or shutil.which("qemu-system-arm") is None,
    reason=f"cross toolchain or QEMU missing ({INSTALL_HINT})")

X_TRUE0 = np.array([0.55, 0.15, 0.3])
X_HAT0 = np.array([0.56, 0.14, 0.32, 5.0, 10.0])


@pytest.fixture(scope="module")
def weights():
    return random_weights(seed=3)


@pytest.fixture(scope="module")
def elfs(tmp_path_factory, weights):
    root = tmp_path_factory.mktemp("hil")
    gen = prepare_sources(root, weights)
    return {"float": build_firmware(gen, root / "build", nn="float", jobs=2),
            "q15": build_firmware(gen, root / "build", nn="q15", jobs=2)}


@pytest.fixture(scope="module")
def session(elfs):
    with HilSession(elfs["float"]) as s:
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
    s = HilSession(elfs["float"])
    with pytest.raises(HilTargetDied, match="QEMU"):
        with s:
            proc = s.target.proc
            proc.kill()
            proc.wait()
            s.target.reset(X_HAT0)
    assert s.target.proc is None and proc.poll() is not None


def test_short_hil_closed_loop_and_replay_agree_with_host(session, weights):
    """3 s of kite time in closed loop through the firmware; then the host reference replayed open loop."""
    model = KiteModel()
    steps, every = 60, 3
    fb = session.feedback(X_HAT0)
    run = minimal_closed_loop(fb, model, X_TRUE0, steps, every, noise_std=0.01, seed=4)
    assert np.all(np.isfinite(run["x_hat"])) and np.all(np.abs(run["u"]) <= 10.0)
    assert max(fb.round_trip_s) < 1.0
    ref = ReferenceFeedback(model, PAPER_EKF["t_e"], PAPER_EKF["Q"], PAPER_EKF["R"], PAPER_EKF["P0"], X_HAT0,
                            weights)
    host = minimal_closed_loop(ref, model, X_TRUE0, steps, every, noise_std=0.01, seed=4)
    fw = replay(session, X_HAT0, host["y"], host["ctrl"])
    import pandas as pd

    df = pd.DataFrame(host["x_hat"], columns=["theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat"])
    df["u"] = host["u"]
    agree = replay_agreement(df, fw)
    assert agree["replay_max_abs_du"] <= 1e-3, agree
    assert agree["replay_max_abs_dx"] <= 1e-4, agree
    stats = session.target.stats()
    assert 0 < stats.stack_high_water < stats.stack_reserve


def test_fixed_point_firmware_runs(elfs):
    with HilSession(elfs["q15"]) as s:
        fb = s.feedback(X_HAT0)
        run = minimal_closed_loop(fb, KiteModel(), X_TRUE0, 20, 1, noise_std=0.01, seed=1)
        assert s.target.stats().nn_fixed
    assert np.all(np.isfinite(run["u"]))
    assert 0 < fb.replies[0].ticks_nn < fb.replies[0].ticks_ekf


def test_replay_run_compares_a_recorded_table_row_by_row(session, weights):
    """The agreement of rule hil_agreement on a tiny DESIGN §3 table: identical for the firmware's own run."""
    import pandas as pd

    from towkite.hil import X_HAT_COLUMNS, replay_run, run_rows

    fb = session.feedback(X_HAT0)
    run = minimal_closed_loop(fb, KiteModel(), X_TRUE0, 12, 3, noise_std=0.01, seed=2)
    table = pd.DataFrame(run["x_hat"], columns=list(X_HAT_COLUMNS))
    table["y_theta"], table["y_phi"] = run["y"][:, 0], run["y"][:, 1]
    table["u"], table["ctrl"], table["run"], table["t"] = run["u"], run["ctrl"], 4, np.arange(12) * 0.05
    table = table.iloc[::-1]  # run_rows puts the rows back in time order
    r = replay_run(session, run_rows(table, 4), X_HAT0)
    assert r["steps"] == 12 and r["max_abs_du"] == 0.0 and r["max_abs_dx"] == 0.0
    table.loc[table["t"] == 0.25, "v0_hat"] += 1e-3
    r = replay_run(session, run_rows(table, 4), X_HAT0)
    assert r["argmax_dx_state"] == "v0_hat" and r["max_abs_dx"] == pytest.approx(1e-3, rel=1e-3)
    assert r["max_abs_dx_angles"] == 0.0
    with pytest.raises(ValueError, match="run 5"):
        run_rows(table, 5)

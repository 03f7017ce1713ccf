"""The wire protocol without QEMU: the firmware's protocol.h against towkite.embedded.protocol, and the host's
frame receiver on a real loopback TCP link, with frames trickling in byte by byte, split anywhere, mixed with
noise, and the low-water mark (SO_RCVLOWAT) that saves wake-ups.

The receiver asks the kernel to wake it only when the bytes it needs for its next decision are there
(QemuTarget._wake_after); these tests check that it never waits for bytes that are not coming and that it
parses exactly what it parsed when it woke for every chunk.
"""

from __future__ import annotations

import re
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import towkite.embedded.qemu as qemu
from towkite.embedded import protocol
from towkite.embedded.protocol import MSG_CALIB_REPLY, MSG_NACK, MSG_STEP_REPLY, HostCounters, encode_frame
from towkite.embedded.qemu import QemuTarget

TIMEOUT_S = 3.0


@pytest.fixture
def link(tmp_path, monkeypatch):
    """``(target, peer)``: a QemuTarget whose socket is connected to ``peer`` (no QEMU process)."""
    monkeypatch.setattr(qemu, "require_tool", lambda name: "/bin/true")
    elf = tmp_path / "fake.elf"
    elf.write_bytes(b"\x7fELF")
    target = QemuTarget(elf, icount_shift=6, timeout_s=TIMEOUT_S, spin_s=0.0)
    server = socket.create_server(("127.0.0.1", 0))
    client = socket.create_connection(server.getsockname())
    peer, _ = server.accept()
    server.close()
    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    client.settimeout(TIMEOUT_S)
    peer.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    target.sock = client
    yield target, peer
    client.close()
    peer.close()


def _send_in_pieces(peer: socket.socket, data: bytes, cuts: list[int], pause_s: float = 0.002) -> threading.Thread:
    """Send ``data`` from a thread, cut at the offsets ``cuts``, pausing between pieces (like QEMU's byte writes)."""
    def run():
        start = 0
        for end in [*cuts, len(data)]:
            peer.sendall(data[start:end])
            start = end
            time.sleep(pause_s)
    thread = threading.Thread(target=run)
    thread.start()
    return thread


def _step_reply(k: int) -> bytes:
    payload = struct.pack("<IBff5fIIIHHHH", k, 0, 1.5, -0.5, *np.linspace(0.1, 0.5, 5), 10, 20, 30, 0, 0, 0, 0)
    return encode_frame(MSG_STEP_REPLY, payload)


def _nack(reason: int = 3) -> bytes:
    return encode_frame(MSG_NACK, struct.pack("<BBHHHH", reason, 0x01, 0, 0, 1, 0))


def _counted_fills(target: QemuTarget) -> list[int]:
    """Record the byte count each wait asks for (patched on the instance)."""
    asked: list[int] = []
    fill = target._fill

    def counting(context, n_bytes, deadline):
        asked.append(n_bytes)
        fill(context, n_bytes, deadline)
    target._fill = counting
    return asked


def test_a_reply_written_a_byte_at_a_time_takes_two_waits(link):
    target, peer = link
    frame = _step_reply(7)
    asked = _counted_fills(target)
    thread = _send_in_pieces(peer, frame, list(range(1, len(frame))), pause_s=0.0005)
    msg_type, payload = target.receive("step 7")
    thread.join()
    assert msg_type == MSG_STEP_REPLY and payload == frame[4:-2]
    assert asked[0] == 4 and asked[-1] <= len(frame) - 4  # the header, then (at most) the rest
    assert len(asked) <= 3, asked  # without the low-water mark: one wait per byte that arrives alone


def test_a_frame_that_ends_the_stream_is_returned_at_once(link):
    """Nothing follows the frame: the receiver must not wait for a byte beyond it (it would time out)."""
    target, peer = link
    for frame in (_nack(), encode_frame(MSG_CALIB_REPLY, struct.pack("<II", 5, 8)), _step_reply(0)):
        thread = _send_in_pieces(peer, frame, [1, 3, 4, 9])
        t0 = time.monotonic()
        msg_type, payload = target.receive("frame")
        thread.join()
        assert time.monotonic() - t0 < TIMEOUT_S / 3
        assert (msg_type, payload) == (frame[2], frame[4:-2])


def test_noise_and_damaged_frames_are_skipped_and_counted_as_before(link):
    """Junk, a lone sync byte, a bad header and a bad CRC ahead of two good frames, cut at random places:
    the frames and the counters are those of the same bytes parsed in one piece (no waiting at all)."""
    target, peer = link
    bad_crc = bytearray(_step_reply(1))
    bad_crc[-1] ^= 0xFF
    stream = (b"\x00\x13\xA5" + b"\xA5\x5A\x81\x07" + bytes(bad_crc) + b"\xA5" + _nack(1) + b"\x42\xA5\x5A"
              + _step_reply(2))
    reference = QemuTarget.__new__(QemuTarget)
    reference.counters, reference._buf = HostCounters(), bytearray(stream)
    expected = [reference.receive("ref") for _ in range(2)]
    rng = np.random.default_rng(0)
    for trial in range(5):
        target.counters, target._buf = HostCounters(), bytearray()
        cuts = sorted(rng.choice(np.arange(1, len(stream)), size=12, replace=False).tolist())
        thread = _send_in_pieces(peer, stream, cuts, pause_s=0.001)
        got = [target.receive(f"trial {trial}") for _ in range(2)]
        thread.join()
        assert got == expected
        assert target.counters == reference.counters
        assert target._buf == reference._buf == bytearray()
    assert reference.counters.bad_crc == 1 and reference.counters.bad_header >= 1


def test_a_half_frame_times_out_naming_the_request(link):
    target, peer = link
    target.sock.settimeout(0.3)
    target.timeout_s = 0.3
    peer.sendall(_step_reply(3)[:20])
    with pytest.raises(qemu.HilTimeout, match="step 3"):
        target.receive("step 3")
    peer.sendall(_step_reply(3)[20:])  # the rest arrives late: the frame is still recognised
    assert target.receive("late step 3")[0] == MSG_STEP_REPLY


def test_a_flood_that_never_forms_a_frame_times_out_at_the_deadline(tmp_path, monkeypatch):
    """A target that keeps sending bytes but never a valid frame (sync pairs with bad headers, junk): every
    chunk that arrives must not restart the wait. The request's timeout is one deadline for the whole reply,
    so the receiver gives up within about ``timeout_s`` (not when the flood ends), naming the target and the
    deadline. The flood is bounded (FLOOD_S) and runs on a local socket pair."""
    monkeypatch.setattr(qemu, "require_tool", lambda name: "/bin/true")
    elf = tmp_path / "flooding.elf"
    elf.write_bytes(b"\x7fELF")
    timeout_s, flood_s = 0.5, 6.0
    target = QemuTarget(elf, icount_shift=6, timeout_s=timeout_s, spin_s=0.0)
    host, peer = socket.socketpair()
    host.settimeout(timeout_s)
    peer.settimeout(0.05)  # a full buffer must not block the flood for ever once the host stops reading
    target.sock = host
    stop = threading.Event()
    noise = b"\xA5\x5A\x81\x07" + bytes(range(60))  # a reply type with a wrong length, then no sync pair

    def flood():
        end = time.monotonic() + flood_s
        while not stop.is_set() and time.monotonic() < end:
            try:
                peer.sendall(noise)
            except OSError:
                pass
            time.sleep(0.0005)

    thread = threading.Thread(target=flood)
    thread.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(qemu.HilTimeout) as err:
            target.receive("step 3")
        elapsed = time.monotonic() - t0
    finally:
        stop.set()
        thread.join()
        host.close()
        peer.close()
    assert elapsed < timeout_s + 0.5, f"the flood held the receiver for {elapsed:.2f} s (deadline {timeout_s} s)"
    message = str(err.value)
    assert "step 3" in message and str(elf) in message and f"{timeout_s} s" in message, message
    assert target.counters.bad_header > 0 and target.counters.sync_skipped > 0


def test_a_closed_link_is_reported_even_below_the_low_water_mark(link):
    target, peer = link
    peer.sendall(_step_reply(4)[:10])
    peer.shutdown(socket.SHUT_WR)
    with pytest.raises(qemu.HilTargetDied, match="closed the link"):
        target.receive("step 4")


# --- protocol.h against towkite.embedded.protocol ---------------------------------------------------------

FIRMWARE_SRC = Path(__file__).resolve().parents[1] / "firmware" / "src"


def _defines(text: str) -> dict[str, int]:
    """The integer ``#define``s of a C header, aliases (``#define A B``) resolved."""
    found = dict(re.findall(r"^#define\s+(\w+)\s+(\S+)", text, flags=re.M))
    values = {}
    for name, value in found.items():
        value = found.get(value, value)
        m = re.fullmatch(r"(0x[0-9A-Fa-f]+|\d+)u?", value)
        if m:
            values[name] = int(m[1], 0)
    return values


def _layouts(text: str) -> dict[str, list[tuple[str, str, int]]]:
    """``LEN_X`` -> fields ``(name, kind, count)`` of each ``/* payload: ... */`` comment above ``#define LEN_X``."""
    layouts = {}
    for body, name in re.findall(r"/\* payload: (.*?)\*/\s*#define (LEN_\w+) ", text, flags=re.S):
        fields, kind = [], None
        for token in re.sub(r"\n\s*\*", " ", body).split(","):
            words = token.split()
            if len(words) == 2:
                kind = words[0]
            m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", words[-1])
            assert kind is not None and m, f"protocol.h: cannot read payload field {token!r} of {name}"
            fields.append((m[1], kind, int(m[2] or 1)))
        layouts[name] = fields
    return layouts


def test_protocol_header_states_the_python_protocol():
    """Every message type, NACK reason, status, flag, frame constant, the measurement bound and payload layout of
    protocol.h equals towkite.embedded.protocol's, and the payload lengths are the layouts' sizes."""
    text = (FIRMWARE_SRC / "protocol.h").read_text()
    d = _defines(text)
    assert bytes([d["PROTO_SYNC0"], d["PROTO_SYNC1"]]) == protocol.SYNC
    assert d["PROTO_MAX_PAYLOAD"] == protocol.MAX_PAYLOAD and d["PROTO_OVERHEAD"] == protocol.FRAME_OVERHEAD
    assert {k: v for k, v in d.items() if k.startswith("MSG_")} == protocol.MESSAGE_TYPES
    assert {k: v for k, v in d.items() if k.startswith("NACK_")} == protocol.NACK_CODES
    assert (d["STEP_FLAG_CONTROL"], d["STEP_STATUS_OK"], d["STEP_STATUS_REPEAT"]) == \
        (protocol.STEP_FLAG_CONTROL, protocol.STEP_STATUS_OK, protocol.STEP_STATUS_REPEAT)
    with_payload = {name: t for name, t in protocol.MESSAGE_TYPES.items() if protocol.PAYLOADS[t].size}
    assert {k for k in d if k.startswith("LEN_")} == {"LEN_" + name[4:] for name in with_payload}
    layouts = _layouts(text)
    for name, t in with_payload.items():
        py = [(f.name, f.kind, f.count) for f in protocol.PAYLOADS[t].fields]
        length = "LEN_" + name[4:]
        assert d[length] == protocol.PAYLOADS[t].size, name
        if length in layouts:
            assert layouts[length] == py, name
    assert set(layouts) == {"LEN_" + n[4:] for n in with_payload} - {"LEN_RESET_ACK"}  # an alias of LEN_STATS_REPLY
    y_max = re.search(r"^#define STEP_Y_ABS_MAX\s+(\S+?)f?$", text, flags=re.M)
    assert y_max and float(y_max[1]) == protocol.STEP_Y_ABS_MAX_RAD, "protocol.h STEP_Y_ABS_MAX"
    ekf = _defines((FIRMWARE_SRC / "ekf.h").read_text())
    assert ekf["EKF_NX"] == protocol.STATE_DIM


def test_firmware_accepts_the_request_lengths_of_the_python_protocol():
    """proto_request_length (protocol.c), the firmware's header check, gives each request type the length
    towkite.embedded.protocol sends, and refuses every other type."""
    text = (FIRMWARE_SRC / "protocol.c").read_text()
    body = text[text.index("int proto_request_length"):]
    body = body[: body.index("\n}\n")]
    d = _defines((FIRMWARE_SRC / "protocol.h").read_text())
    lengths, pending = {}, []
    for case, ret in re.findall(r"case (\w+):|return (?:\(int\))?(-?\w+);", body):
        if case:
            pending.append(case)
        else:
            for c in pending:
                lengths[d[c]] = int(ret) if ret.lstrip("-").isdigit() else d[ret]
            pending = []
    assert lengths == protocol.REQUEST_LEN
    assert "default:\n        return -1;" in body

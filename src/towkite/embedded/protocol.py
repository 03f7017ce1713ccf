"""The wire protocol between the host and the firmware: the one Python definition of it.

A frame is ``A5 5A type len payload[len] crc16``: the sync pair, the message type, the payload length, the
payload and the CRC-16/CCITT-FALSE over type, len and payload, little endian throughout (integers and
floats). ``firmware/src/protocol.h`` states the same constants and payload layouts for the C side;
``tests/test_hil_framing.py`` parses that header and fails on any disagreement with this module.

A frame that fails its CRC or header check is rejected and counted on both sides and never acted on; the
firmware answers a bad request with a NACK, and a repeated step index makes it resend its last reply
unchanged (status :data:`STEP_STATUS_REPEAT`), so the host can retry safely. A STEP whose measurement is not
finite, or beyond :data:`STEP_Y_ABS_MAX_RAD`, is refused before it touches the filter (NACK_BAD_VALUE,
NACK_OUT_OF_RANGE, both counted in ``err_value``): the next valid STEP continues the run as if it had not come.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np

__all__ = [
    "SYNC", "MAX_PAYLOAD", "HEADER_LEN", "FRAME_OVERHEAD", "STATE_DIM",
    "MSG_STEP", "MSG_RESET", "MSG_SHUTDOWN", "MSG_STATS", "MSG_CALIB",
    "MSG_STEP_REPLY", "MSG_RESET_ACK", "MSG_STATS_REPLY", "MSG_CALIB_REPLY", "MSG_NACK", "MESSAGE_TYPES",
    "STEP_Y_ABS_MAX_RAD", "NACK_BAD_CRC", "NACK_BAD_HEADER", "NACK_SEQUENCE", "NACK_NOT_READY", "NACK_BAD_VALUE",
    "NACK_OUT_OF_RANGE", "NACK_CODES", "NACK_REASONS", "STEP_FLAG_CONTROL", "STEP_STATUS_OK", "STEP_STATUS_REPEAT",
    "STEP_STATUS",
    "Field", "Layout", "PAYLOADS", "REQUEST_LEN", "REPLY_LEN",
    "StepReply", "TargetStats", "Nack", "HostCounters",
    "crc16", "encode_frame", "encode_step", "encode_reset", "encode_calibration",
    "decode_step_reply", "decode_stats", "decode_nack", "decode_calibration", "take_frame",
]

#: The two bytes every frame starts with (protocol.h PROTO_SYNC0, PROTO_SYNC1).
SYNC = b"\xA5\x5A"
#: Largest payload of a frame [B] (PROTO_MAX_PAYLOAD).
MAX_PAYLOAD = 64
#: Bytes of a frame header (sync, type, len) [B].
HEADER_LEN = 4
#: Bytes of a frame around its payload: header and CRC [B] (PROTO_OVERHEAD).
FRAME_OVERHEAD = 6
#: Components of the estimate carried by RESET and STEP replies, [θ, φ, ψ, E0, v0] (ekf.h EKF_NX).
STATE_DIM = 5

# host -> target
MSG_STEP, MSG_RESET, MSG_SHUTDOWN, MSG_STATS, MSG_CALIB = 0x01, 0x02, 0x03, 0x04, 0x05
# target -> host
MSG_STEP_REPLY, MSG_RESET_ACK, MSG_STATS_REPLY, MSG_CALIB_REPLY, MSG_NACK = 0x81, 0x82, 0x84, 0x85, 0xEE
#: Every message type by its name in protocol.h.
MESSAGE_TYPES = {"MSG_STEP": MSG_STEP, "MSG_RESET": MSG_RESET, "MSG_SHUTDOWN": MSG_SHUTDOWN,
                 "MSG_STATS": MSG_STATS, "MSG_CALIB": MSG_CALIB, "MSG_STEP_REPLY": MSG_STEP_REPLY,
                 "MSG_RESET_ACK": MSG_RESET_ACK, "MSG_STATS_REPLY": MSG_STATS_REPLY,
                 "MSG_CALIB_REPLY": MSG_CALIB_REPLY, "MSG_NACK": MSG_NACK}

#: Largest |y| [rad] of a STEP's measurement the firmware accepts (protocol.h STEP_Y_ABS_MAX). y = [θ, φ] are
#: tether angles: θ ∈ (0, π/2) and φ within the wind window while the kite flies, plus noise of a few 0.01 rad;
#: φ is not wrapped, so a looping kite carries it to tens of rad over a 70 s run. 1000 rad (~160 turns) is far
#: beyond any of that, and keeps the angles an update can move the estimate to well inside the range where the
#: firmware's sin/cos are accurate (|x| < 8000, fastmath.c). A larger |y| is no measurement (garbage, a unit
#: error): accepted, it would be finite and poison the filter until the next RESET.
STEP_Y_ABS_MAX_RAD = 1000.0

#: Reasons of a NACK (its first payload byte).
NACK_BAD_CRC, NACK_BAD_HEADER, NACK_SEQUENCE, NACK_NOT_READY, NACK_BAD_VALUE, NACK_OUT_OF_RANGE = 1, 2, 3, 4, 5, 6
#: Every NACK reason by its name in protocol.h.
NACK_CODES = {"NACK_BAD_CRC": NACK_BAD_CRC, "NACK_BAD_HEADER": NACK_BAD_HEADER, "NACK_SEQUENCE": NACK_SEQUENCE,
              "NACK_NOT_READY": NACK_NOT_READY, "NACK_BAD_VALUE": NACK_BAD_VALUE,
              "NACK_OUT_OF_RANGE": NACK_OUT_OF_RANGE}
#: What each NACK reason means, as the host's error messages say it.
NACK_REASONS = {NACK_BAD_CRC: "bad CRC", NACK_BAD_HEADER: "bad header", NACK_SEQUENCE: "step out of sequence",
                NACK_NOT_READY: "step before reset", NACK_BAD_VALUE: "non-finite value",
                NACK_OUT_OF_RANGE: f"measurement out of range (|y| > {STEP_Y_ABS_MAX_RAD:g} rad)"}

#: Bit of a STEP request's ``flags``: the controller is due on this step.
STEP_FLAG_CONTROL = 0x01
#: ``status`` of a STEP reply: a new step, or the unchanged reply of an already processed one.
STEP_STATUS_OK, STEP_STATUS_REPEAT = 0, 1
#: ``status`` of a STEP reply as recorded in a campaign table's ``status`` column.
STEP_STATUS = {STEP_STATUS_OK: "ok", STEP_STATUS_REPEAT: "repeat"}


@dataclass(frozen=True)
class Field:
    """One field of a payload: its name (as in protocol.h), its type and how many values it holds."""

    name: str
    kind: str  # "u8", "u16", "u32" or "f32"
    count: int = 1


_STRUCT_CODES = {"u8": "B", "u16": "H", "u32": "I", "f32": "f"}


@dataclass(frozen=True)
class Layout:
    """A packed little-endian payload: fields in wire order, no padding."""

    fields: tuple[Field, ...]

    def __post_init__(self) -> None:
        for f in self.fields:
            if f.kind not in _STRUCT_CODES or f.count < 1:
                raise ValueError(f"payload field {f.name!r}: kind must be one of {sorted(_STRUCT_CODES)} and "
                                 f"count at least 1, got {f.kind!r} x {f.count}")

    @cached_property
    def struct(self) -> struct.Struct:
        """The :class:`struct.Struct` of the payload."""
        codes = (f"{f.count if f.count > 1 else ''}{_STRUCT_CODES[f.kind]}" for f in self.fields)
        return struct.Struct("<" + "".join(codes))

    @property
    def size(self) -> int:
        """Payload length [B]."""
        return self.struct.size


def _layout(*fields: tuple) -> Layout:
    return Layout(tuple(Field(*f) for f in fields))


_COUNTERS = (("err_crc", "u16"), ("err_header", "u16"), ("err_seq", "u16"), ("err_value", "u16"))

#: The payload of every message type (an empty layout for a message without payload).
PAYLOADS: dict[int, Layout] = {
    MSG_STEP: _layout(("k", "u32"), ("flags", "u8"), ("y_theta", "f32"), ("y_phi", "f32")),
    MSG_RESET: _layout(("x0", "f32", STATE_DIM)),
    MSG_SHUTDOWN: _layout(),
    MSG_STATS: _layout(),
    MSG_CALIB: _layout(("n", "u32")),
    MSG_STEP_REPLY: _layout(("k", "u32"), ("status", "u8"), ("u", "f32"), ("u_prev", "f32"),
                            ("x_hat", "f32", STATE_DIM), ("ticks_ekf", "u32"), ("ticks_nn", "u32"),
                            ("ticks_frame", "u32"), *_COUNTERS),
    MSG_RESET_ACK: _layout(*_COUNTERS, ("sync_skipped", "u32"), ("stack_high_water", "u32"),
                           ("stack_reserve", "u32"), ("uart_overruns", "u32"), ("nn_fixed", "u8")),
    MSG_CALIB_REPLY: _layout(("n", "u32"), ("ticks", "u32")),
    MSG_NACK: _layout(("reason", "u8"), ("type", "u8"), *_COUNTERS),
}
PAYLOADS[MSG_STATS_REPLY] = PAYLOADS[MSG_RESET_ACK]
#: Payload length [B] of each host -> target type (what the firmware accepts).
REQUEST_LEN = {t: PAYLOADS[t].size for t in (MSG_STEP, MSG_RESET, MSG_SHUTDOWN, MSG_STATS, MSG_CALIB)}
#: Payload length [B] of each target -> host type (what the host accepts).
REPLY_LEN = {t: PAYLOADS[t].size for t in (MSG_STEP_REPLY, MSG_RESET_ACK, MSG_STATS_REPLY, MSG_CALIB_REPLY,
                                           MSG_NACK)}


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
    """Counters and stack use reported by the firmware (RESET acknowledgement and STATS reply)."""

    err_crc: int
    err_header: int
    err_seq: int
    err_value: int
    sync_skipped: int
    stack_high_water: int
    stack_reserve: int
    uart_overruns: int
    nn_fixed: bool


@dataclass(frozen=True)
class Nack:
    """A refused request: the reason, the refused type and the firmware's error counters."""

    reason: int
    type: int
    err_crc: int
    err_header: int
    err_seq: int
    err_value: int

    def describe(self) -> str:
        """The reason in words, the refused type and the counters, for an error message."""
        counts = [self.err_crc, self.err_header, self.err_seq, self.err_value]
        return (f"{NACK_REASONS.get(self.reason, self.reason)} (type 0x{self.type:02x}, target counters "
                f"crc/header/seq/value = {counts})")


@dataclass
class HostCounters:
    """Frames the host rejected and retries it made."""

    bad_crc: int = 0
    bad_header: int = 0
    sync_skipped: int = 0
    nacks: int = 0
    retries: int = 0


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, unreflected, no final xor; check value
    ``crc16(b"123456789") == 0x29B1``), by ``binascii.crc_hqx``, which is that CRC with the init passed in."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(msg_type: int, payload: bytes = b"") -> bytes:
    """A complete frame of ``msg_type`` with ``payload`` (at most :data:`MAX_PAYLOAD` bytes)."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = bytes([msg_type, len(payload)]) + payload
    return SYNC + body + struct.pack("<H", crc16(body))


def encode_step(k: int, y: Sequence[float], control_now: bool) -> bytes:
    """STEP request: step index ``k``, measurement ``y = [θ, φ]`` [rad], controller flag."""
    flags = STEP_FLAG_CONTROL if control_now else 0
    return encode_frame(MSG_STEP, PAYLOADS[MSG_STEP].struct.pack(int(k), flags, float(y[0]), float(y[1])))


def encode_reset(x0: Sequence[float]) -> bytes:
    """RESET request: the filter's initial estimate ``x0 = [θ, φ, ψ, E0, v0]``."""
    return encode_frame(MSG_RESET, PAYLOADS[MSG_RESET].struct.pack(*x0))


def encode_calibration(n: int) -> bytes:
    """CALIB request: run a loop of 2n instructions and report its ticks."""
    return encode_frame(MSG_CALIB, PAYLOADS[MSG_CALIB].struct.pack(int(n)))


def decode_step_reply(payload: bytes) -> StepReply:
    """The :class:`StepReply` of a STEP reply's payload."""
    v = PAYLOADS[MSG_STEP_REPLY].struct.unpack(payload)
    return StepReply(v[0], v[1], v[2], v[3], np.array(v[4:4 + STATE_DIM], dtype=float), *v[4 + STATE_DIM:])


def decode_stats(payload: bytes) -> TargetStats:
    """The :class:`TargetStats` of a RESET acknowledgement's or STATS reply's payload."""
    return TargetStats(*PAYLOADS[MSG_STATS_REPLY].struct.unpack(payload))


def decode_nack(payload: bytes) -> Nack:
    """The :class:`Nack` of a NACK's payload."""
    return Nack(*PAYLOADS[MSG_NACK].struct.unpack(payload))


def decode_calibration(payload: bytes) -> tuple[int, int]:
    """``(n, ticks)`` of a CALIB reply's payload."""
    n, ticks = PAYLOADS[MSG_CALIB_REPLY].struct.unpack(payload)
    return n, ticks


def take_frame(buf: bytearray, counters: HostCounters) -> tuple[int, bytes] | int:
    """Take the first valid target -> host frame out of the receive buffer ``buf``.

    Bytes before a sync pair, and frames with an unknown type, a wrong length for their type or a bad CRC, are
    dropped from ``buf`` and counted in ``counters`` (``sync_skipped``, ``bad_header``, ``bad_crc``).

    Returns
    -------
    tuple or int
        ``(type, payload)`` of the frame, removed from ``buf``; or, if ``buf`` holds no complete frame yet,
        the number of bytes [B] (≥ 1) that must arrive before anything more can be decided.
    """
    while True:
        i = buf.find(SYNC)
        if i < 0:
            keep = 1 if buf[-1:] == SYNC[:1] else 0
            counters.sync_skipped += len(buf) - keep
            del buf[: len(buf) - keep]
            return HEADER_LEN - len(buf)  # any frame starts with a whole header
        if i > 0:
            counters.sync_skipped += i
            del buf[:i]
        if len(buf) < HEADER_LEN:
            return HEADER_LEN - len(buf)
        msg_type, length = buf[2], buf[3]
        if REPLY_LEN.get(msg_type) != length:
            counters.bad_header += 1
            del buf[:2]
            continue
        if len(buf) < FRAME_OVERHEAD + length:
            return FRAME_OVERHEAD + length - len(buf)
        body = bytes(buf[2: HEADER_LEN + length])
        crc = buf[HEADER_LEN + length] | (buf[HEADER_LEN + 1 + length] << 8)
        if crc16(body) != crc:
            counters.bad_crc += 1
            del buf[:2]
            continue
        del buf[: FRAME_OVERHEAD + length]
        return msg_type, body[2:]

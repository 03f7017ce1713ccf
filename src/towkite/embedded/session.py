"""Hardware in the loop: the firmware under QEMU as an :class:`~towkite.sim.control.OutputFeedback`.

The host runs the plant and the noise; the firmware runs the EKF every t_e and the network every t_c.

Typical use::

    with HilSession(elf, icount_shift=6, timeout_s=5.0, spin_s=0.0, clock_hz=89e6, cpi=1.25) as hil:
        fb = hil.feedback(x0_hat)           # resets the firmware's filter to x0_hat
        out = fb.step(y, k, control_now)    # -> FeedbackOutput

or, with the settings of a config's ``firmware`` section, ``HilSettings.from_config(cfg).session(elf)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from towkite.embedded.protocol import STATE_DIM, STEP_STATUS, StepReply, TargetStats
from towkite.embedded.qemu import QemuTarget
from towkite.sim.control import FeedbackOutput

__all__ = ["HilSettings", "HilFeedback", "HilSession", "instructions_to_ms", "replay"]


def instructions_to_ms(instructions: float, clock_hz: float, cpi: float) -> float:
    """Time [ms] of ``instructions`` on a chip at ``clock_hz`` [Hz] with ``cpi`` cycles per instruction."""
    return float(instructions) * cpi / clock_hz * 1e3


@dataclass(frozen=True)
class HilSettings:
    """How the host runs the firmware under QEMU and converts its counts into time on the chip.

    Attributes
    ----------
    icount_shift : int
        QEMU's ``-icount shift`` (config ``firmware.icount_shift``), see :class:`QemuTarget`.
    timeout_s : float
        Deadline of one request [s]: its whole valid reply, retries included (``firmware.timeout_s``), see
        :class:`QemuTarget`.
    spin_s : float
        Reply poll before the blocking wait [s] (``firmware.reply_poll_s``), see :class:`QemuTarget`.
    clock_hz : float
        Clock of the chip the instruction counts are converted for [Hz] (``firmware.clock_mhz`` × 1e6).
    cpi : float
        Cycles per instruction assumed for that conversion (``firmware.cpi_assumed``).
    """

    icount_shift: int
    timeout_s: float
    spin_s: float
    clock_hz: float
    cpi: float

    #: The keys of a config's ``firmware`` section that :meth:`from_config` reads.
    CONFIG_KEYS = ("icount_shift", "timeout_s", "reply_poll_s", "clock_mhz", "cpi_assumed")

    @classmethod
    def from_config(cls, firmware: Mapping[str, Any]) -> HilSettings:
        """The settings of a config's ``firmware`` section (at least the keys :data:`CONFIG_KEYS`)."""
        missing = [k for k in cls.CONFIG_KEYS if k not in firmware]
        if missing:
            raise KeyError(f"config firmware section lacks {', '.join(f'firmware.{k}' for k in missing)} "
                           f"(see config/README.md#firmware)")
        poll, timeout = float(firmware["reply_poll_s"]), float(firmware["timeout_s"])
        if not 0.0 <= poll < timeout:
            raise ValueError(f"firmware.reply_poll_s must be in [0, firmware.timeout_s = {timeout}) s, got {poll!r}")
        return cls(icount_shift=int(firmware["icount_shift"]), timeout_s=timeout, spin_s=poll,
                   clock_hz=float(firmware["clock_mhz"]) * 1e6, cpi=float(firmware["cpi_assumed"]))

    def session(self, elf: Path | str, link: str = "uart") -> HilSession:
        """A :class:`HilSession` of ``elf``, an image of ``link`` (:data:`~towkite.embedded.qemu.LINKS`), with
        these settings (not started: use it in a ``with``)."""
        return HilSession(elf, icount_shift=self.icount_shift, timeout_s=self.timeout_s, spin_s=self.spin_s,
                          clock_hz=self.clock_hz, cpi=self.cpi, link=link)


@dataclass
class HilFeedback:
    """The firmware as an :class:`towkite.sim.control.OutputFeedback` (EKF + network on target).

    ``solve_s`` is the network's time on the configured chip (instruction count × ``cpi`` / ``clock_hz``,
    config ``firmware.cpi_assumed`` and ``firmware.clock_mhz``), not the host's wall time. ``status`` is the
    firmware's reply status (:data:`~towkite.embedded.protocol.STEP_STATUS`: ``"ok"``, ``"repeat"``) where
    the controller ran or where it is not ``"ok"``, else ``""``. ``replies`` keeps every
    :class:`~towkite.embedded.protocol.StepReply` and ``round_trip_s`` the host round trips [s].
    """

    target: QemuTarget
    ticks_per_instruction: float
    clock_hz: float
    cpi: float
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
        See :class:`~towkite.embedded.qemu.QemuTarget`.
    clock_hz, cpi
        Clock [Hz] and cycles per instruction converting the network's instruction count into ``solve_s``
        (config ``firmware.clock_mhz`` × 1e6 and ``firmware.cpi_assumed``).
    link : {"uart", "semihost"}
        The image's serial link, see :class:`~towkite.embedded.qemu.QemuTarget`.
    """

    def __init__(self, elf: Path | str, *, icount_shift: int, timeout_s: float, spin_s: float, clock_hz: float,
                 cpi: float, link: str = "uart") -> None:
        if not (float(clock_hz) > 0 and float(cpi) > 0):
            raise ValueError(f"clock_hz and cpi must be positive, got {clock_hz!r} and {cpi!r}")
        self.target = QemuTarget(elf, icount_shift=icount_shift, timeout_s=timeout_s, spin_s=spin_s, link=link)
        self.clock_hz = float(clock_hz)
        self.cpi = float(cpi)
        self.ticks_per_instruction = float("nan")
        self.final_stats: TargetStats | None = None

    def __enter__(self) -> HilSession:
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
    out = {"u": np.empty(n), "u_prev": np.empty(n), "x_hat": np.empty((n, STATE_DIM)),
           "ticks_ekf": np.empty(n, dtype=np.int64), "ticks_nn": np.empty(n, dtype=np.int64),
           "ticks_frame": np.empty(n, dtype=np.int64)}
    for k in range(n):
        r = session.target.step(k, y[k], bool(ctrl[k]))
        out["u"][k], out["u_prev"][k], out["x_hat"][k] = r.u, r.u_prev, r.x_hat
        out["ticks_ekf"][k], out["ticks_nn"][k], out["ticks_frame"][k] = r.ticks_ekf, r.ticks_nn, r.ticks_frame
    return out

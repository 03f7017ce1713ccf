"""The firmware's own computation on the host, and the row-by-row comparison of two campaign tables.

:class:`NativeFeedback` is an :class:`towkite.sim.control.OutputFeedback` that runs the firmware's EKF, networks and
step logic (``firmware/src`` with the generated sources, compiled for the host by
:func:`towkite.embedded.firmware.build_host_library`, float or Q15) where a HIL run sends frames to the image under
QEMU: the reset at x̂₀ and ``node_step`` once per plant step, after the checks the firmware's STEP handler makes
first (a measurement that is not finite as a float, or beyond :data:`~towkite.embedded.protocol.STEP_Y_ABS_MAX_RAD`,
is refused). Both builds keep IEEE single precision without contraction and the firmware's own tanh, sin and cos,
so a run flown with it gives the rows of the same run flown under QEMU, bit for bit, but for ``solve_s`` (here the
host's wall time of the step, there the network's time on the chip): ``tests/test_native.py`` compares them on the
smoke run's HIL campaigns, float and Q15.

:func:`first_difference` names the first row and column where two campaign tables differ (None: equal but for the
columns left out).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import pandas as pd

from towkite.embedded.firmware import HostFirmware
from towkite.embedded.protocol import STEP_Y_ABS_MAX_RAD
from towkite.sim.control import FeedbackOutput

__all__ = ["NativeFeedback", "first_difference"]


class NativeFeedback:
    """The firmware's EKF and controller of a host library as the output feedback of one run.

    Parameters
    ----------
    firmware : HostFirmware
        The host library (:func:`towkite.embedded.firmware.build_host_library`); one run at a time uses it.
    x0_hat : sequence of float, shape (5,)
        The run's initial estimate [θ, φ, ψ, E0, v0]; the filter starts there (as float32), u = u_prev = 0.
    """

    def __init__(self, firmware: HostFirmware, x0_hat: Sequence[float]) -> None:
        x0_hat = np.asarray(x0_hat, dtype=float).reshape(5)
        if not np.all(np.isfinite(x0_hat)):
            raise ValueError(f"x0_hat must be finite, got {x0_hat.tolist()}")
        self.firmware = firmware
        firmware.reset(x0_hat)

    def step(self, y: np.ndarray, k: int, control_now: bool) -> FeedbackOutput:
        """``node_step`` of step ``k`` on the measurement ``y`` [rad] (as float32, as the STEP frame carries it).

        Raises
        ------
        ValueError
            If ``y`` is not finite as a float or lies beyond ±STEP_Y_ABS_MAX_RAD (the firmware refuses such a frame).
        FloatingPointError
            If the firmware's EKF or network meets a non-finite value.
        """
        with np.errstate(over="ignore"):  # a double beyond the float range becomes an infinity, refused below
            y32 = np.asarray(y, dtype=float).reshape(2).astype(np.float32)
        if not np.all(np.isfinite(y32)):
            raise ValueError(f"measurement of step {k} is not finite as a float: {y32.tolist()}")
        if np.any(np.abs(y32) > np.float32(STEP_Y_ABS_MAX_RAD)):
            raise ValueError(f"measurement of step {k} lies beyond ±{STEP_Y_ABS_MAX_RAD} rad: {y32.tolist()}")
        start = time.perf_counter()
        u, u_prev, x_hat = self.firmware.step(k, y32, control_now)
        solve_s = time.perf_counter() - start if control_now else 0.0
        return FeedbackOutput(u=u, x_hat=x_hat, u_prev=u_prev, status="ok" if control_now else "", solve_s=solve_s)


def first_difference(a: pd.DataFrame, b: pd.DataFrame, ignore: Sequence[str] = ("solve_s",)) -> str | None:
    """Where two campaign tables first differ, in words, or None if they are equal but for ``ignore``.

    Columns are compared as data, value by value (floats by their bits, so -0.0 and 0.0 differ and NaN equals the
    same NaN); the message names the columns, or the first differing row's run, its step within the run, its time
    and every column that differs there.
    """
    cols_a, cols_b = [c for c in a.columns if c not in ignore], [c for c in b.columns if c not in ignore]
    if cols_a != cols_b:
        return f"the columns differ: {cols_a} against {cols_b}"
    if len(a) != len(b):
        return f"{len(a)} rows against {len(b)}"
    differs = np.zeros(len(a), dtype=bool)
    per_column = {}
    for c in cols_a:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype == y.dtype and x.dtype.kind == "f":
            d = x.view(f"i{x.dtype.itemsize}") != y.view(f"i{y.dtype.itemsize}")
        else:
            d = np.asarray(x != y, dtype=bool)
        per_column[c] = d
        differs |= d
    if not differs.any():
        return None
    row = int(np.flatnonzero(differs)[0])
    run = a["run"].iloc[row] if "run" in a else None
    step = row - int(np.flatnonzero(a["run"].to_numpy() == run)[0]) if run is not None else row
    t = f", t = {a['t'].iloc[row]} s" if "t" in a else ""
    where = [f"{c} {a[c].iloc[row]!r} against {b[c].iloc[row]!r}" for c in cols_a if per_column[c][row]]
    return f"run {run}, step {step}{t} (row {row}): " + "; ".join(where)

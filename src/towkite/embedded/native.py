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

:class:`NativeLoop` is the same computation with its loop in C as well (``csrc/native_loop.c``, which
:func:`build_native_library` builds into the host library): a shard's runs one after another, each plant step
CasADi's C of :func:`towkite.sim.plant.plant_step_function` compiled as :func:`towkite.compiled.compiled_function`
compiles it (the virtual machine's numbers), each controller step the firmware's ``node_step``, each row's true
thrust and height CasADi's C of :func:`towkite.sim.plant.thrust_height_function`, compiled alike. It gives the rows of
:class:`NativeFeedback` in :func:`~towkite.sim.closed_loop.simulate_run`, but ``solve_s``, which is the loop's wall
time shared out over the controller calls: a table per run (:meth:`NativeLoop.fly`) or the runs' rows in one table
(:meth:`NativeLoop.fly_frame`, a campaign's shard). The compiled plant functions are set up once per process.

:func:`first_difference` names the first row and column where two campaign tables differ (None: equal but for the
columns left out).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from towkite import compiled
from towkite.embedded.firmware import HOST_CFLAGS, HostFirmware, build_host_library
from towkite.embedded.protocol import STATE_DIM, STEP_Y_ABS_MAX_RAD
from towkite.model import KiteModel
from towkite.sim.closed_loop import LoopTiming, run_frame, runs_frame
from towkite.sim.control import FeedbackOutput
from towkite.sim.draws import RunDraw
from towkite.sim.plant import plant_step_function, thrust_height_function

__all__ = ["NativeFeedback", "NativeLoop", "build_native_library", "cached_native_library", "first_difference",
           "native_library_key"]

#: The closed loop around the firmware's node_step, a host-only unit of the library :func:`build_native_library` builds.
LOOP_SOURCE = Path(__file__).with_name("csrc") / "native_loop.c"

#: ``native_fly_runs``' failure codes (csrc/native_loop.c) and what they mean.
NATIVE_FAILURES = {1: "the measurement is not finite as a float (the firmware refuses it)",
                   2: f"the measurement lies beyond ±{STEP_Y_ABS_MAX_RAD} rad (the firmware refuses it)",
                   3: "the firmware's EKF or network met a non-finite value",
                   4: "the plant state became non-finite", 5: "bad arguments"}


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


def build_native_library(source_dir: Path | str, gen_dir: Path | str, out_dir: Path | str, *,
                         fixed: bool = False) -> Path:
    """The firmware's host library (:func:`towkite.embedded.firmware.build_host_library`, float or ``fixed`` Q15)
    with the closed loop ``native_fly_runs`` (``csrc/native_loop.c``, the same flags) that :class:`NativeLoop` calls."""
    return build_host_library(source_dir, gen_dir, out_dir, fixed=fixed, extra_sources=(LOOP_SOURCE,))


def native_library_key(source_dir: Path | str, gen_dir: Path | str, *, fixed: bool = False) -> str:
    """SHA-256 of what :func:`build_native_library` compiles: every file of the firmware's ``src/`` and of
    ``gen_dir`` (names and bytes), the loop's source, the host flags and the network's selection."""
    h = hashlib.sha256()
    for label, folder in (("src", Path(source_dir) / "src"), ("gen", Path(gen_dir))):
        for path in sorted(p for p in folder.iterdir() if p.is_file()):
            data = path.read_bytes()
            h.update(f"\0{label}/{path.name}\0{len(data)}\0".encode() + data)
    h.update(LOOP_SOURCE.read_bytes())
    h.update(("\0" + " ".join(HOST_CFLAGS) + f"\0NN_FIXED={int(bool(fixed))}").encode())
    return h.hexdigest()


def cached_native_library(source_dir: Path | str, gen_dir: Path | str, *, fixed: bool = False,
                          root: Path | str | None = None) -> Path:
    """:func:`build_native_library`'s library in the compiled-library cache (:func:`towkite.compiled.cache_dir`, or
    ``root``), built once per :func:`native_library_key`: the shards of a campaign, and the campaigns flying the same
    network, load one build instead of compiling it each (1.3 s a shard here). Built in a temporary folder beside it
    and renamed into place, so a concurrent job never loads a partial library.
    """
    folder = Path(root or compiled.cache_dir()) / "native" / native_library_key(source_dir, gen_dir, fixed=fixed)
    lib = folder / ("libtowkite_fw_q.so" if fixed else "libtowkite_fw.so")
    if lib.is_file():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    build = Path(tempfile.mkdtemp(prefix=".build-", dir=folder))
    try:
        os.replace(build_native_library(source_dir, gen_dir, build, fixed=fixed), lib)
    finally:
        shutil.rmtree(build, ignore_errors=True)
    return lib


@dataclass(frozen=True, eq=False)
class _LoadedFunction:
    """A CasADi function's C (:func:`towkite.compiled.compiled_function_library`) loaded for a loop in C to call.

    Attributes
    ----------
    library : ctypes.CDLL
        The loaded library (kept, so that ``address`` stays valid).
    address : ctypes.c_void_p
        The function, with CasADi's calling convention.
    iw, w : numpy.ndarray
        Its integer and real work arrays (sizes from ``<name>_work``).
    """

    library: ctypes.CDLL
    address: ctypes.c_void_p
    iw: np.ndarray
    w: np.ndarray

    @classmethod
    def load(cls, function: ca.Function) -> "_LoadedFunction":
        """Compile ``function`` into the cache (or find it there) and load it."""
        library = ctypes.CDLL(str(compiled.compiled_function_library(function).path))
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(library, f"{function.name()}_work")(*(ctypes.byref(v) for v in sizes))
        return cls(library, ctypes.cast(getattr(library, function.name()), ctypes.c_void_p),
                   np.zeros(max(1, sizes[2].value), dtype=np.int64), np.zeros(max(1, sizes[3].value), dtype=np.float64))


#: The plant functions of :func:`_plant_functions`, per (kite parameters, t_e [s], substeps).
_PLANT_FUNCTIONS: dict[tuple, tuple[_LoadedFunction, _LoadedFunction]] = {}


def _plant_functions(model: KiteModel, t_e: float, plant_substeps: int) -> tuple[_LoadedFunction, _LoadedFunction]:
    """The plant's step (:func:`~towkite.sim.plant.plant_step_function`) and its true thrust and height
    (:func:`~towkite.sim.plant.thrust_height_function`), loaded once per process for each kite, plant step and number
    of substeps: building the symbolic RK4 and generating its C costs more than flying a short shard.

    The key is the model's parameters (a :class:`~towkite.model.KiteModel` is a function of them), so the shards of a
    campaign, each with its own model object, share one set-up.
    """
    key = (model.params, float(t_e), int(plant_substeps))
    if key not in _PLANT_FUNCTIONS:
        _PLANT_FUNCTIONS[key] = (_LoadedFunction.load(plant_step_function(model, float(t_e), int(plant_substeps))),
                                 _LoadedFunction.load(thrust_height_function(model)))
    return _PLANT_FUNCTIONS[key]


@lru_cache(maxsize=32)
def _loop_library(path: str) -> ctypes.CDLL:
    """The host library at ``path`` with ``native_fly_runs``' signature declared, loaded once per process (the
    dynamic loader maps a path once anyway).

    Raises
    ------
    ValueError
        If the library has no ``native_fly_runs`` (a host build without the loop).
    """
    lib = ctypes.CDLL(path)
    try:
        fly_runs = lib.native_fly_runs
    except AttributeError:
        raise ValueError(f"{path} has no native_fly_runs: build the host library with build_native_library, which "
                         "adds the loop") from None
    dbl = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
    flt = np.ctypeslib.ndpointer(dtype=np.float32, flags="C_CONTIGUOUS")
    i64 = np.ctypeslib.ndpointer(dtype=np.int64, flags="C_CONTIGUOUS")
    i32 = np.ctypeslib.ndpointer(dtype=np.int32, flags="C_CONTIGUOUS")
    fly_runs.restype = ctypes.c_int
    fly_runs.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_double,  # runs, n_steps, control_every, t_e
                         ctypes.c_void_p, i64, dbl, ctypes.c_void_p, i64, dbl,  # the two functions, their work arrays
                         dbl, flt, dbl, dbl, dbl, dbl,  # x0, x0_hat, E0, wind, noise, v0
                         dbl, dbl, dbl, dbl, dbl, dbl, dbl, i32]  # state, y, u, u_prev, x_hat, thrust, height, fail
    return lib


@dataclass(frozen=True, eq=False)
class _Flight:
    """The per-step records of a shard's runs as ``native_fly_runs`` leaves them (R runs of n steps).

    Attributes
    ----------
    state : numpy.ndarray, shape (R, n, 3)
        True states [rad].
    x_hat : numpy.ndarray, shape (R, n, 5)
        The firmware's estimates (its floats, as doubles).
    ys : numpy.ndarray, shape (R, n, 2)
        Measurements [rad].
    u, u_prev : numpy.ndarray, shape (R, n)
        Applied input and the input before the latest controller call (the firmware's floats, as doubles) [-].
    thrust_n, height : numpy.ndarray, shape (R, n)
        True thrust [N] and height [m].
    ctrl : numpy.ndarray of bool, shape (n,)
        Controller rows.
    solve_s : numpy.ndarray, shape (n,)
        The loop's wall time shared out over the controller calls [s] (0 between calls).
    status : list of str, length n
        "ok" at the controller rows, "" between them.
    """

    state: np.ndarray
    x_hat: np.ndarray
    ys: np.ndarray
    u: np.ndarray
    u_prev: np.ndarray
    thrust_n: np.ndarray
    height: np.ndarray
    ctrl: np.ndarray
    solve_s: np.ndarray
    status: list[str]


def _pieces(*shapes: tuple[int, ...]) -> list[np.ndarray]:
    """Uninitialised C-contiguous float64 arrays of ``shapes``, consecutive pieces of one block: fresh memory in one
    large piece costs a fraction of what many pieces cost to fault in (numpy asks for huge pages above a few MB)."""
    sizes = [int(np.prod(shape)) for shape in shapes]
    block, ends = np.empty(sum(sizes)), np.cumsum(sizes)
    return [block[end - size:end].reshape(shape) for shape, size, end in zip(shapes, sizes, ends)]


class NativeLoop:
    """The closed loop of runs in C around the firmware's host build (``native_fly_runs``).

    The plant's compiled functions and the loaded library are set up once per process and shared by every loop on
    the same kite, plant step and library (one loop flies at a time: they share the firmware's state and work arrays).

    Parameters
    ----------
    firmware_library : path
        The host library with the loop (:func:`build_native_library`, float or Q15).
    model : KiteModel
        The kite model of the plant.
    t_e : float
        Plant step [s].
    plant_substeps : int
        RK4 substeps per plant step (``sim.plant_substeps``).
    """

    def __init__(self, firmware_library: Path | str, model: KiteModel, t_e: float, plant_substeps: int) -> None:
        self.model, self.t_e, self.plant_substeps = model, float(t_e), int(plant_substeps)
        self._lib = _loop_library(str(Path(firmware_library).resolve()))
        self._plant, self._thrust_height = _plant_functions(model, self.t_e, self.plant_substeps)

    def fly(self, draws: Sequence[RunDraw], x0_hats: np.ndarray, timing: LoopTiming, noise_std: float,
            metas: Sequence[dict]) -> list[pd.DataFrame]:
        """Fly the runs of ``draws`` from the initial estimates ``x0_hats`` (runs, 5); each run's rows, as
        :func:`~towkite.sim.closed_loop.simulate_run` gives them with :class:`NativeFeedback`.

        Raises
        ------
        ValueError
            If the arguments do not give one draw, estimate and setting per run, ``noise_std`` is negative, or the
            firmware refuses a measurement (the message names the campaign, run and step).
        FloatingPointError
            If the firmware's EKF or network, or the plant, meets a non-finite value (the message names them).
        """
        if len(draws) == 0:
            self._check(draws, x0_hats, noise_std, metas)
            return []
        f = self._fly_arrays(draws, x0_hats, timing, noise_std, metas)
        return [run_frame(draw, timing, noise_std, meta, f.state[r], f.x_hat[r], f.ys[r], f.u[r], f.u_prev[r], f.ctrl,
                          f.solve_s, list(f.status), f.thrust_n[r], f.height[r])
                for r, (draw, meta) in enumerate(zip(draws, metas))]

    def fly_frame(self, draws: Sequence[RunDraw], x0_hats: np.ndarray, timing: LoopTiming, noise_std: float,
                  metas: Sequence[dict]) -> pd.DataFrame:
        """Fly the runs of ``draws`` as :meth:`fly` does; their rows in one table, built at once
        (:func:`~towkite.sim.closed_loop.runs_frame`): ``pd.concat(fly(...), ignore_index=True)`` but ``solve_s``.

        Raises
        ------
        ValueError
            As :meth:`fly`, and if there is no run.
        FloatingPointError
            As :meth:`fly`.
        """
        if len(draws) == 0:
            raise ValueError("no runs to fly: a table of runs needs at least one draw")
        f = self._fly_arrays(draws, x0_hats, timing, noise_std, metas)
        return runs_frame(draws, timing, noise_std, metas, f.state, f.x_hat, f.ys, f.u, f.u_prev, f.ctrl, f.solve_s,
                          f.status, f.thrust_n, f.height)

    @staticmethod
    def _check(draws: Sequence[RunDraw], x0_hats: np.ndarray, noise_std: float, metas: Sequence[dict]) -> np.ndarray:
        """``x0_hats`` as (runs, 5) doubles, after checking the arguments (:meth:`fly`'s ValueError)."""
        if not noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0 rad, got {noise_std!r}")
        x0_hats = np.asarray(x0_hats, dtype=float).reshape(-1, STATE_DIM)
        if not len(draws) == len(x0_hats) == len(metas):
            raise ValueError(f"{len(draws)} draws, {len(x0_hats)} initial estimates and {len(metas)} run settings: "
                             "one of each per run")
        return x0_hats

    def _fly_arrays(self, draws: Sequence[RunDraw], x0_hats: np.ndarray, timing: LoopTiming, noise_std: float,
                    metas: Sequence[dict]) -> _Flight:
        """One call of ``native_fly_runs`` on the runs of ``draws`` (at least one): their per-step records (pieces of
        one block with the loop's inputs, which a table built on them keeps whole)."""
        x0_hats = self._check(draws, x0_hats, noise_std, metas)
        runs, n = len(draws), timing.n_steps
        wind = np.array([[d.wind.v_m, d.wind.v_A, d.wind.v_f, d.wind.v_off] for d in draws], dtype=float)
        x0 = np.ascontiguousarray(np.stack([d.x0 for d in draws]), dtype=float)
        E0 = np.array([d.E0 for d in draws], dtype=float)
        noise, v0, state, ys, x_hat, u, u_prev, thrust_n, height = _pieces(
            (runs, n, 2), (runs, n), (runs, n, 3), (runs, n, 2), (runs, n, STATE_DIM), *[(runs, n)] * 4)
        for r, d in enumerate(draws):
            np.multiply(noise_std, d.measurement_noise(n), out=noise[r])
            # each run's v0 as KitePlant.thrust_and_height forms it (numpy's sin, not C's)
            v0[r] = d.wind.speed(np.arange(n) * timing.t_e)
        fail = np.zeros(3, dtype=np.int32)
        plant, th = self._plant, self._thrust_height
        start = time.perf_counter()
        code = self._lib.native_fly_runs(runs, n, timing.control_every, self.t_e, plant.address, plant.iw, plant.w,
                                         th.address, th.iw, th.w, x0, np.ascontiguousarray(x0_hats, dtype=np.float32),
                                         E0, wind, noise, v0, state, ys, u, u_prev, x_hat, thrust_n, height, fail)
        wall_s = time.perf_counter() - start
        if code != 0:
            what = NATIVE_FAILURES.get(int(fail[0]), f"failure {int(fail[0])}")
            run = draws[int(fail[1])].run if 0 <= fail[1] < runs else int(fail[1])
            error = FloatingPointError if fail[0] in (3, 4) else ValueError
            raise error(f"campaign {metas[0].get('campaign')!r}, run {run}, step {int(fail[2])}: {what}")
        ctrl = np.arange(n) % timing.control_every == 0
        solve_s = np.where(ctrl, wall_s / (runs * int(ctrl.sum())), 0.0)
        return _Flight(state, x_hat, ys, u, u_prev, thrust_n, height, ctrl, solve_s, np.where(ctrl, "ok", "").tolist())

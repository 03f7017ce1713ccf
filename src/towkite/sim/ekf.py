"""Extended Kalman filter on the augmented state [θ, φ, ψ, E0, v0] (paper §V).

Discrete time: the prediction is one RK4 step over t_e with the input held, E0 and v0 are random walks,
and the paper's Q is the per-step covariance of the discrete process noise. Jacobians are exact, from
the one CasADi model. The same discrete map and Jacobian feed the generated C EKF of the firmware.

The update is filterpy's ``filterpy.kalman.update`` (Joseph form) written out: the same numpy calls on the same
operands in the same order, so the same numbers to the bit (``tests/test_ekf.py`` compares it with filterpy's
function), without that function's per-call argument handling (reshapes, scalar checks, a new identity matrix), which
was over a third of a host closed-loop step (docs/measurements.md#2026-12-18-cheaper-steps-outside-the-solver has the
measurements). The prediction evaluates the
CasADi map on bound buffers (:mod:`towkite.casadi_buffer`) into a dense F allocated once. The estimates equal
filterpy's class-based filter's to 1e-12 (``tests/test_ekf.py``).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from towkite import compiled
from towkite.casadi_buffer import BufferedFunction, dense_scatter
from towkite.model import KiteModel

N_AUG = 5
#: Measurement matrix: y = [θ, φ] + w.
H_MEASURE = np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0]])
_H_T = H_MEASURE.T  # the transposed view filterpy's update forms on every call
_EYE = np.eye(N_AUG)  # the identity it builds on every call (read only)
EKF_RK4_SUBSTEPS = 1


def ekf_transition(model: KiteModel, t_e: float) -> ca.Function:
    """Discrete augmented transition ``f_d(xa, u) -> xa_next`` over ``t_e`` [s] (RK4, 1 step)."""
    xa = ca.SX.sym("xa", N_AUG)
    u = ca.SX.sym("u")
    step = model.rk4_step(t_e, EKF_RK4_SUBSTEPS, name="ekf_rk4")
    x_next = step(xa[:3], u, xa[3], xa[4])
    return ca.Function("ekf_f", [xa, u], [ca.vertcat(x_next, xa[3], xa[4])], ["xa", "u"], ["xa_next"])


def ekf_transition_jacobian(model: KiteModel, t_e: float) -> ca.Function:
    """Transition and its exact Jacobian: ``ekf_fF(xa, u) -> (xa_next, F)`` with F = ∂f_d/∂xa (5 × 5)."""
    f = ekf_transition(model, t_e)
    xa = ca.SX.sym("xa", N_AUG)
    u = ca.SX.sym("u")
    x_next = f(xa, u)
    return ca.Function("ekf_fF", [xa, u], [x_next, ca.jacobian(x_next, xa)], ["xa", "u"], ["xa_next", "F"])


@lru_cache(maxsize=16)
def _shared_transition_jacobian(model: KiteModel, t_e: float) -> ca.Function:
    """:func:`ekf_transition_jacobian`, built once per model object and step ``t_e`` [s] (immutable, shared)."""
    return ekf_transition_jacobian(model, t_e)


@lru_cache(maxsize=16)
def _bank_transition_jacobian(model: KiteModel, t_e: float) -> ca.Function:
    """:func:`_shared_transition_jacobian` compiled to C (:func:`towkite.compiled.compiled_function`: the same
    numbers); without a C compiler the SX function itself (the warning is the plant bank's)."""
    function = _shared_transition_jacobian(model, t_e)
    return function if compiled.compiler() is None else compiled.compiled_function(function)


def _covariances(Q, R, P0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The diagonal matrices of the EKF's ``Q`` (5), ``R`` (2) and ``P0`` (5) after checking their entries.

    Raises
    ------
    ValueError
        If one has the wrong number of entries or an entry that is not positive; the message names it.
    """
    out = []
    for name, arr, n in (("Q", Q, N_AUG), ("R", R, 2), ("P0", P0, N_AUG)):
        arr = np.asarray(arr, dtype=float)
        if arr.shape != (n,):
            raise ValueError(f"EKF {name} must have {n} entries, got shape {arr.shape}")
        if np.any(arr <= 0):
            raise ValueError(f"EKF {name} must be positive, got {arr.tolist()}")
        out.append(np.diag(arr))
    return out[0], out[1], out[2]


class KiteEKF:
    """EKF for the kite with measurement of θ and φ (filterpy's Kalman update, see the module docstring).

    Parameters
    ----------
    model : KiteModel
        The kite model.
    t_e : float
        Filter step [s].
    Q : array_like, shape (5,)
        Diagonal of the per-step process-noise covariance.
    R : array_like, shape (2,)
        Diagonal of the measurement-noise covariance [rad²].
    P0 : array_like, shape (5,)
        Diagonal of the initial estimate covariance.
    x0 : array_like, shape (5,)
        Initial estimate [θ, φ, ψ, E0, v0].
    """

    def __init__(self, model: KiteModel, t_e: float, Q, R, P0, x0) -> None:
        self._Q, self._R, P0 = _covariances(Q, R, P0)
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (N_AUG,):
            raise ValueError(f"EKF x0 must have {N_AUG} entries, got shape {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"EKF initial estimate must be finite, got {x0.tolist()}")
        self._fF = _shared_transition_jacobian(model, float(t_e))
        self._buffered = BufferedFunction(self._fF)
        self._xa_in, self._u_in = self._buffered.args
        self._x_out, self._F_nonzeros = self._buffered.res
        self._F_index = dense_scatter(self._fF.sparsity_out(1))
        self._F = np.zeros((N_AUG, N_AUG))  # dense and C-ordered, as numpy.asarray(DM) of the plain call; the
        # prediction writes the same entries every step, the others stay +0.0
        self._x = x0.copy()
        self._P = P0

    @property
    def x(self) -> np.ndarray:
        """Current estimate [θ, φ, ψ, E0, v0], shape (5,)."""
        return self._x

    @property
    def P(self) -> np.ndarray:
        """Current estimate covariance, shape (5, 5)."""
        return self._P

    def predict(self, u: float) -> None:
        """Propagate the estimate over one t_e with input ``u`` held: x ← f_d(x, u), P ← F P Fᵀ + Q."""
        self._xa_in[:] = self._x
        self._u_in[0] = u
        self._buffered()
        self._x = self._x_out.copy()
        F = self._F
        F[self._F_index] = self._F_nonzeros
        self._P = F @ self._P @ F.T + self._Q

    def update(self, y: np.ndarray) -> None:
        """Correct the estimate with a measurement ``y = [θ, φ]`` [rad].

        Raises
        ------
        ValueError
            If ``y`` holds a NaN or an infinity.
        """
        y = np.asarray(y, dtype=float).reshape(2)
        if not (math.isfinite(y[0]) and math.isfinite(y[1])):
            raise ValueError(f"EKF measurement must be finite, got y = {y.tolist()}")
        x, P, R, H = self._x, self._P, self._R, H_MEASURE
        # filterpy.kalman.update(x, P, y, R, H), line for line
        residual = y - np.dot(H, x)
        S = np.dot(np.dot(H, P), _H_T) + R
        K = np.dot(np.dot(P, _H_T), np.linalg.inv(S))
        I_KH = _EYE - np.dot(K, H)
        self._x = x + np.dot(K, residual)
        self._P = np.dot(np.dot(I_KH, P), I_KH.T) + np.dot(np.dot(K, R), K.T)


class KiteEKFBank:
    """The EKFs of several runs, stepped together: each run's estimate that of its own :class:`KiteEKF`, to the bit.

    The transition is ``ekf_fF.map(R)`` (CasADi's serial map: the single function's instructions once per run,
    compiled to C by :func:`towkite.compiled.compiled_function`, which performs the same operations), and
    every numpy product of :class:`KiteEKF` becomes the same product on a stack of matrices. numpy's ``matmul``
    evaluates a stack one matrix at a time with the BLAS call it makes for a single pair, so each run's numbers are
    those of its own filter (``tests/test_lockstep.py`` compares them bit for bit).

    Parameters
    ----------
    model : KiteModel
        The kite model.
    t_e : float
        Filter step [s].
    Q : array_like, shape (5,)
        Diagonal of the per-step process-noise covariance.
    R : array_like, shape (2,)
        Diagonal of the measurement-noise covariance [rad²].
    P0 : array_like, shape (5,)
        Diagonal of the initial estimate covariance.
    x0 : array_like, shape (runs, 5)
        Initial estimate of each run [θ, φ, ψ, E0, v0].
    runs : sequence of int, optional
        The runs' indices, which error messages name (default 0 … runs − 1).
    """

    def __init__(self, model: KiteModel, t_e: float, Q, R, P0, x0, runs=None) -> None:
        x0 = np.array(x0, dtype=float, ndmin=2)
        if x0.ndim != 2 or x0.shape[1] != N_AUG or len(x0) == 0:
            raise ValueError(f"EKF bank initial estimates must have shape (runs, {N_AUG}), got {x0.shape}")
        self.runs = len(x0)
        self.run_ids = list(range(self.runs)) if runs is None else [int(r) for r in runs]
        bad = np.flatnonzero(~np.isfinite(x0).all(axis=1))
        if len(bad):
            raise ValueError(f"EKF initial estimate of run {self.run_ids[bad[0]]} must be finite, "
                             f"got {x0[bad[0]].tolist()}")
        self._Q, self._R, P0 = _covariances(Q, R, P0)
        fF = _bank_transition_jacobian(model, float(t_e))
        self._buffered = BufferedFunction(fF.map(self.runs))
        xa_in, self._u_in = self._buffered.args
        self._xa_in = xa_in.reshape(self.runs, N_AUG)
        x_out, F_nonzeros = self._buffered.res
        self._x_out = x_out.reshape(self.runs, N_AUG)
        self._F_nonzeros = F_nonzeros.reshape(self.runs, -1)  # run r's Jacobian nonzeros, in the single order
        rows, cols = dense_scatter(fF.sparsity_out(1))
        self._F_index = (slice(None), rows, cols)
        self._F = np.zeros((self.runs, N_AUG, N_AUG))
        self._x = x0.copy()
        self._P = np.repeat(P0[None], self.runs, axis=0)

    @property
    def x(self) -> np.ndarray:
        """Current estimates, shape (runs, 5)."""
        return self._x

    @property
    def P(self) -> np.ndarray:
        """Current estimate covariances, shape (runs, 5, 5)."""
        return self._P

    def predict(self, u: np.ndarray) -> None:
        """:meth:`KiteEKF.predict` of every run, run r with input ``u[r]`` (shape (runs,))."""
        self._xa_in[:] = self._x
        self._u_in[:] = u
        self._buffered()
        self._x = self._x_out.copy()
        F = self._F
        F[self._F_index] = self._F_nonzeros
        self._P = F @ self._P @ F.transpose(0, 2, 1) + self._Q

    def update(self, y: np.ndarray) -> None:
        """:meth:`KiteEKF.update` of every run, run r with measurement ``y[r]`` (shape (runs, 2)) [rad].

        Raises
        ------
        ValueError
            If a measurement holds a NaN or an infinity; the message names the first such run.
        """
        y = np.asarray(y, dtype=float).reshape(self.runs, 2)
        bad = np.flatnonzero(~np.isfinite(y).all(axis=1))
        if len(bad):
            raise ValueError(f"EKF measurement of run {self.run_ids[bad[0]]} must be finite, "
                             f"got y = {y[bad[0]].tolist()}")
        x, P, R, H = self._x, self._P, self._R, H_MEASURE
        # KiteEKF.update on stacks: the same products, a matrix (or vector) at a time
        residual = y - np.matmul(H, x[:, :, None])[:, :, 0]
        S = np.matmul(np.matmul(H, P), _H_T) + R
        K = np.matmul(np.matmul(P, _H_T), np.linalg.inv(S))
        I_KH = _EYE - np.matmul(K, H)
        self._x = x + np.matmul(K, residual[:, :, None])[:, :, 0]
        self._P = np.matmul(np.matmul(I_KH, P), I_KH.transpose(0, 2, 1)) + np.matmul(np.matmul(K, R),
                                                                                     K.transpose(0, 2, 1))

"""EKF on [θ, φ, ψ, E0, v0]: statistical consistency, accuracy on the paper's plant, input checks."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.stats import chi2

from towkite.model import KiteModel, wrap_angle
from towkite.sim.ekf import H_MEASURE, N_AUG, KiteEKF, ekf_transition, ekf_transition_jacobian
from towkite.sim.plant import KitePlant, Wind, measure

T_E = 0.05
# Paper §V.
Q_PAPER = np.array([0.001, 0.001, 0.05, 0.005, 1.0])
R_PAPER = np.array([0.01, 0.01])
P0_PAPER = np.array([0.01, 0.01, 0.01, 0.1, 0.2])
X0_HAT = np.array([0.6, 0.1, 0.3, 5.0, 10.0])


# --------------------------------------------------------------------------------------------------
# (a) consistency: the filter on a plant that is exactly its own model
# --------------------------------------------------------------------------------------------------

#: Process noise of the consistency test: the paper's Q scaled by 1/100 (standard deviations by 1/10).
#: With the paper's Q itself the simulated "truth" random-walks v0 by 1 m/s per step (±14 m/s over
#: 200 steps) and θ by 0.03 rad per step: measured, the truth then reaches v0 < −20 m/s and θ < 0, where
#: the kite model is meaningless and singular (sin θ = 0). Scaled, the truth stays physical (measured
#: θ ∈ [0.40, 1.25], v0 ∈ [5.9, 13.7] m/s, E0 ∈ [4.2, 5.9]) and the test checks what it is for: that
#: predict/update implement the Kalman recursion with this Q, R and the exact Jacobian.
Q_CONSISTENCY = Q_PAPER / 100
M_RUNS, K_STEPS = 50, 200


def _nees_runs(Q_true, Q_filter, seed0=1000):
    """NEES of M_RUNS runs × K_STEPS steps; truth x_{k+1} = f_d(x_k, u_k) + N(0, Q), y = H x + N(0, R)."""
    model = KiteModel()
    f = ekf_transition(model, T_E)
    nees = np.empty((M_RUNS, K_STEPS))
    for m in range(M_RUNS):
        rng = np.random.default_rng(seed0 + m)
        x = X0_HAT + np.sqrt(P0_PAPER) * rng.standard_normal(N_AUG)  # truth drawn from the filter's prior
        ekf = KiteEKF(model, T_E, Q_filter, R_PAPER, P0_PAPER, X0_HAT)
        u_last = 0.0  # the input of the step before; first used at k = 1
        for k in range(K_STEPS):
            u = 5.0 * np.sin(0.3 * k)  # exercises the input path (u enters E = E0 − c̃u²)
            if k > 0:
                x = np.asarray(f(x, u_last), dtype=float).ravel() + np.sqrt(Q_true) * rng.standard_normal(N_AUG)
                ekf.predict(u_last)
            ekf.update(H_MEASURE @ x + np.sqrt(R_PAPER) * rng.standard_normal(2))
            e = x - ekf.x
            nees[m, k] = e @ np.linalg.solve(ekf.P, e)
            u_last = u
    return nees


def _band(n_runs, dof=N_AUG, level=0.99):
    """Two-sided band of the average of n_runs independent χ²(dof) variables: χ²(n_runs·dof)/n_runs."""
    a = (1 - level) / 2
    return chi2.ppf(a, n_runs * dof) / n_runs, chi2.ppf(1 - a, n_runs * dof) / n_runs


@pytest.fixture(scope="module")
def consistent_nees():
    return _nees_runs(Q_CONSISTENCY, Q_CONSISTENCY)


def test_ensemble_nees_in_chi2_band(consistent_nees):
    """Bar-Shalom's test: at every step k, M·ε̄_k ~ χ²(M·5) for M independent runs.

    Band (two-sided 99 %, M = 50): [3.92, 6.23]. Under consistency ~99 % of the 200 steps fall inside;
    the steps are correlated in time, so the fraction is noisier than a binomial — we require ≥ 95 %
    (measured: 100 %). A filter with a wrong Q, R or Jacobian drifts out of the band at most steps.
    """
    lo, hi = _band(M_RUNS)
    avg = consistent_nees.mean(axis=0)
    inside = np.mean((avg > lo) & (avg < hi))
    assert inside >= 0.95, f"only {inside:.1%} of steps have the ensemble NEES in [{lo:.2f}, {hi:.2f}]"


def test_grand_average_nees_in_chi2_band(consistent_nees):
    """Average over all runs and steps, in the band of an average of M independent χ²(5).

    The NEES of one run is correlated in time, so the 10 000 values are not independent and the band
    χ²(M·K·5)/(M·K) (±1.2 %) would be too narrow. Each run's time average has mean 5 and a variance at
    most that of a single χ²(5) (an average of equally distributed variables never has a larger
    variance), so the band of M independent χ²(5), [3.92, 6.23], is a valid (conservative) band.
    Measured: 5.00.
    """
    lo, hi = _band(M_RUNS)
    grand = consistent_nees.mean()
    assert lo < grand < hi, f"average NEES {grand:.3f} outside [{lo:.2f}, {hi:.2f}]"


def test_nees_detects_a_mistuned_filter():
    """Power check: the same truth with a filter whose Q is 10× too small fails the band."""
    nees = _nees_runs(Q_CONSISTENCY, Q_CONSISTENCY / 10)
    lo, hi = _band(M_RUNS)
    assert nees.mean() > hi


# --------------------------------------------------------------------------------------------------
# (b) the paper's plant: σ = 0.01 rad, fixed E0, sine wind, a kite flying figure-eights
# --------------------------------------------------------------------------------------------------

SIGMA = 0.01
N_FLIGHTS, FLIGHT_STEPS = 6, 1200          # 6 runs × 60 s
SETTLE_ANGLES, SETTLE_PSI = 40, 200        # 2 s and 10 s


def _figure_eight(x, side):
    """Heading controller on the true state: aim ψ at ±1.2 rad, switch side at |φ| = 0.4 rad.

    φ̇ ∝ −sin ψ, so ψ = +1.2 sweeps φ down and ψ = −1.2 up; the turn passes through ψ = 0 (cos ψ = 1,
    the kite climbs). Measured: θ ∈ [0.53, 1.24], |φ| ≤ 0.47, h ≥ 200 m over 12 draws of Table I.
    """
    if x[1] < -0.4:
        side = -1
    elif x[1] > 0.4:
        side = 1
    return float(np.clip(8.0 * wrap_angle(1.2 * side - x[2]), -10.0, 10.0)), side


def _fly(seed, feed_input=True):
    rng = np.random.default_rng(seed)
    model = KiteModel()
    E0 = rng.uniform(4, 6)
    wind = Wind(rng.uniform(8, 12), rng.uniform(0, 1), rng.uniform(0.05, 0.15), rng.uniform(0, 2 * np.pi))
    plant = KitePlant(model, T_E, 10, E0, wind)
    x = np.array([rng.uniform(0.5, 0.7), rng.uniform(-0.3, 0.3), rng.uniform(-1, 1)])
    ekf = KiteEKF(model, T_E, Q_PAPER, R_PAPER, P0_PAPER,
                  np.r_[x + np.sqrt(P0_PAPER[:3]) * rng.standard_normal(3), 5.0, 10.0])
    side, u = 1, 0.0
    err = np.empty((FLIGHT_STEPS, 3))
    for k in range(FLIGHT_STEPS):
        if k > 0:
            ekf.predict(u if feed_input else 0.0)
        ekf.update(measure(x, SIGMA * rng.standard_normal(2)))
        err[k] = [ekf.x[0] - x[0], ekf.x[1] - x[1], wrap_angle(ekf.x[2] - x[2])]
        u, side = _figure_eight(x, side)
        x = plant.step(x, u, k)
    return err


@pytest.fixture(scope="module")
def flights():
    return [_fly(seed) for seed in range(N_FLIGHTS)]


def test_measured_angles_tracked_better_than_the_raw_measurement(flights):
    """RMS θ̂ − θ and φ̂ − φ over t ≥ 2 s below 0.006 rad in every run.

    Measured over 12 runs: 0.0037–0.0044 rad. The raw measurement's error is σ = 0.01 rad, so the bound
    demands real filtering, with ~35 % margin over the worst run seen.
    """
    for seed, err in enumerate(flights):
        rms = np.sqrt(np.mean(err[SETTLE_ANGLES:, :2] ** 2, axis=0))
        assert np.all(rms < 0.006), f"run {seed}: RMS θ, φ error {rms} rad"


def test_psi_error_bounded_after_convergence(flights):
    """ψ (not measured) after 10 s: RMS error < 0.12 rad and |error| < 0.35 rad in every run.

    Measured over 12 runs: RMS 0.027–0.078 rad, max 0.10–0.21 rad (it peaks in the turns, where ψ̇ is
    largest and v0, E0 are still uncertain).
    """
    for seed, err in enumerate(flights):
        psi = err[SETTLE_PSI:, 2]
        assert np.sqrt(np.mean(psi**2)) < 0.12, f"run {seed}: RMS ψ error {np.sqrt(np.mean(psi**2)):.3f} rad"
        assert np.max(np.abs(psi)) < 0.35, f"run {seed}: max ψ error {np.max(np.abs(psi)):.3f} rad"


def test_psi_bound_detects_a_filter_that_ignores_the_input():
    """Power check: predicting with u = 0 instead of the applied input breaks the ψ bound."""
    psi = _fly(0, feed_input=False)[SETTLE_PSI:, 2]
    assert np.sqrt(np.mean(psi**2)) > 0.12


# --------------------------------------------------------------------------------------------------
# discrete map, Jacobian and the recursion itself
# --------------------------------------------------------------------------------------------------

def test_transition_is_one_rk4_step_with_random_walk_parameters():
    model = KiteModel()
    xa, u = np.array([0.7, -0.2, 1.1, 4.6, 11.0]), 3.0
    got = np.asarray(ekf_transition(model, T_E)(xa, u), dtype=float).ravel()
    rk4 = np.asarray(model.rk4_step(T_E, 1)(xa[:3], u, xa[3], xa[4]), dtype=float).ravel()
    np.testing.assert_array_equal(got[:3], rk4)
    np.testing.assert_array_equal(got[3:], xa[3:])


def test_jacobian_matches_central_differences():
    """F = ∂f_d/∂x_a against central differences (h = 1e-6: truncation ~h² ≈ 1e-12, rounding ~1e-10)."""
    model = KiteModel()
    fF = ekf_transition_jacobian(model, T_E)
    f = ekf_transition(model, T_E)
    xa, u = np.array([0.7, -0.2, 1.1, 4.6, 11.0]), -2.0
    F = np.asarray(fF(xa, u)[1], dtype=float)
    h = 1e-6
    num = np.column_stack([
        (np.asarray(f(xa + h * e, u)).ravel() - np.asarray(f(xa - h * e, u)).ravel()) / (2 * h) for e in np.eye(N_AUG)
    ])
    np.testing.assert_allclose(F, num, atol=1e-8, rtol=0)


def test_one_predict_update_equals_the_textbook_recursion():
    model = KiteModel()
    ekf = KiteEKF(model, T_E, Q_PAPER, R_PAPER, P0_PAPER, X0_HAT)
    u, y = 2.0, np.array([0.62, 0.08])
    x_pred, F = (np.asarray(a, dtype=float) for a in ekf_transition_jacobian(model, T_E)(X0_HAT, u))
    x_pred = x_pred.ravel()
    P_pred = F @ np.diag(P0_PAPER) @ F.T + np.diag(Q_PAPER)
    S = H_MEASURE @ P_pred @ H_MEASURE.T + np.diag(R_PAPER)
    K = P_pred @ H_MEASURE.T @ np.linalg.inv(S)
    x_exp = x_pred + K @ (y - H_MEASURE @ x_pred)
    P_exp = (np.eye(N_AUG) - K @ H_MEASURE) @ P_pred
    ekf.predict(u)
    ekf.update(y)
    np.testing.assert_allclose(ekf.x, x_exp, rtol=1e-12, atol=1e-14)
    # filterpy uses the Joseph form; it equals (I − KH)P up to rounding for the optimal gain.
    np.testing.assert_allclose(ekf.P, P_exp, rtol=1e-9, atol=1e-14)


# --------------------------------------------------------------------------------------------------
# (c) bad inputs
# --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [[np.nan, 0.1], [0.6, np.inf], [-np.inf, np.nan]])
def test_non_finite_measurement_raises_saying_so(bad):
    ekf = KiteEKF(KiteModel(), T_E, Q_PAPER, R_PAPER, P0_PAPER, X0_HAT)
    x_before, P_before = ekf.x.copy(), ekf.P.copy()
    with pytest.raises(ValueError, match="finite"):
        ekf.update(np.array(bad))
    np.testing.assert_array_equal(ekf.x, x_before)  # the estimate is not touched
    np.testing.assert_array_equal(ekf.P, P_before)


@pytest.mark.parametrize("name, kwargs", [
    ("Q", {"Q": [0.001, 0.001, 0.05, 0.005]}),
    ("Q", {"Q": np.diag(Q_PAPER)}),          # a matrix where a diagonal is expected
    ("R", {"R": [0.01, 0.01, 0.01]}),
    ("P0", {"P0": [0.01] * 6}),
    ("x0", {"x0": [0.6, 0.1, 0.3]}),
    ("R", {"R": [0.01, 0.0]}),               # not positive
    ("Q", {"Q": [0.001, -0.001, 0.05, 0.005, 1.0]}),
])
def test_bad_shapes_and_values_raise(name, kwargs):
    args = {"Q": Q_PAPER, "R": R_PAPER, "P0": P0_PAPER, "x0": X0_HAT, **kwargs}
    with pytest.raises(ValueError, match=name):
        KiteEKF(KiteModel(), T_E, args["Q"], args["R"], args["P0"], args["x0"])


def test_non_finite_initial_estimate_raises():
    with pytest.raises(ValueError, match="finite"):
        KiteEKF(KiteModel(), T_E, Q_PAPER, R_PAPER, P0_PAPER, [0.6, np.nan, 0.3, 5.0, 10.0])


def test_jacobian_is_a_casadi_function_of_the_model():
    fF = ekf_transition_jacobian(KiteModel(), T_E)
    assert isinstance(fF, ca.Function) and fF.size_out(1) == (N_AUG, N_AUG)


# --------------------------------------------------------------------------------------------------
# the fast path against the straightforward one (plain CasADi call + filterpy's update)
# --------------------------------------------------------------------------------------------------

class FilterpyReference:
    """The EKF written the straightforward way: the plain CasADi call and filterpy's ExtendedKalmanFilter."""

    def __init__(self, model, t_e, Q, R, P0, x0):
        from filterpy.kalman import ExtendedKalmanFilter

        self.fF = ekf_transition_jacobian(model, t_e)
        self.f = ExtendedKalmanFilter(dim_x=N_AUG, dim_z=2)
        self.f.x, self.f.P = np.asarray(x0, dtype=float).copy(), np.diag(P0)
        self.f.Q, self.f.R = np.diag(Q), np.diag(R)

    def predict(self, u):
        x_next, F = self.fF(self.f.x, u)
        self.f.x = np.asarray(x_next, dtype=float).ravel()
        F = np.asarray(F, dtype=float)
        self.f.P = F @ self.f.P @ F.T + self.f.Q

    def update(self, y):
        self.f.update(np.asarray(y, dtype=float).reshape(2), HJacobian=lambda _x: H_MEASURE, Hx=lambda x: H_MEASURE @ x)


def test_filter_equals_filterpy_and_the_plain_casadi_call():
    """1,400 predict/update steps of a flown kite (the paper's Q, R, P0) against filterpy's
    ExtendedKalmanFilter on the plain CasADi call: x̂ and P equal to 1e-12 (the function form of filterpy's
    update multiplies H P Hᵀ in another order, so the last bits may differ)."""
    rng = np.random.default_rng(5)
    model = KiteModel()
    plant = KitePlant(model, T_E, 10, 5.3, Wind(10.5, 0.8, 0.12, 2.0))
    x = np.array([0.6, 0.2, -0.4])
    x0_hat = np.r_[x + 0.1 * rng.standard_normal(3), 5.0, 10.0]
    fast = KiteEKF(model, T_E, Q_PAPER, R_PAPER, P0_PAPER, x0_hat)
    ref = FilterpyReference(model, T_E, Q_PAPER, R_PAPER, P0_PAPER, x0_hat)
    side, u = 1, 0.0
    for k in range(1400):
        if k > 0:
            fast.predict(u)
            ref.predict(u)
            np.testing.assert_allclose(fast.x, ref.f.x, rtol=0, atol=1e-12, err_msg=f"predict {k}")
            np.testing.assert_allclose(fast.P, ref.f.P, rtol=0, atol=1e-12, err_msg=f"predict {k}")
        y = measure(x, 0.01 * rng.standard_normal(2))
        fast.update(y)
        ref.update(y)
        np.testing.assert_allclose(fast.x, ref.f.x, rtol=0, atol=1e-12, err_msg=f"update {k}")
        np.testing.assert_allclose(fast.P, ref.f.P, rtol=0, atol=1e-12, err_msg=f"update {k}")
        u, side = _figure_eight(fast.x, side)
        u += 1e-3 * rng.standard_normal()  # inputs off any grid
        x = plant.step(x, u, k)


def test_update_is_filterpys_function_to_the_bit():
    """The written-out update against ``filterpy.kalman.update`` on 300 steps of a flown kite: x̂ and P equal
    bit for bit (the same numpy calls on the same operands), and the prediction reuses its F buffer cleanly."""
    from filterpy.kalman import update as filterpy_update

    rng = np.random.default_rng(11)
    model = KiteModel()
    plant = KitePlant(model, T_E, 10, 5.3, Wind(10.5, 0.8, 0.12, 2.0))
    x = np.array([0.6, 0.2, -0.4])
    ekf = KiteEKF(model, T_E, Q_PAPER, R_PAPER, P0_PAPER, np.r_[x + 0.1 * rng.standard_normal(3), 5.0, 10.0])
    side, u = 1, 0.0
    for k in range(300):
        if k > 0:
            ekf.predict(u)
        y = measure(x, 0.01 * rng.standard_normal(2))
        x_ref, P_ref = filterpy_update(ekf.x.copy(), ekf.P.copy(), y, np.diag(R_PAPER), H_MEASURE)
        ekf.update(y)
        assert np.array_equal(ekf.x, x_ref) and np.array_equal(ekf.P, P_ref), f"update {k}"
        u, side = _figure_eight(ekf.x, side)
        x = plant.step(x, u, k)


def test_filters_of_one_model_share_the_compiled_map_but_not_their_state():
    model = KiteModel()
    a = KiteEKF(model, T_E, Q_PAPER, R_PAPER, P0_PAPER, X0_HAT)
    b = KiteEKF(model, T_E, Q_PAPER, R_PAPER, P0_PAPER, X0_HAT + 0.01)
    assert a._fF is b._fF  # built once per model and t_e
    a.predict(1.0)
    b.predict(1.0)
    assert not np.array_equal(a.x, b.x)
    x_before = a.x.copy()
    b.predict(-3.0)  # b's evaluation must not touch a's estimate (separate buffers, copied results)
    np.testing.assert_array_equal(a.x, x_before)

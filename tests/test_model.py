"""The CasADi kite model against eq. (11a)–(11h) and (13) of paper §V, computed by hand with math.

The reference values below never call the model: they restate the paper's equations with ``math``.
Tolerance: relative 1e-12 — both sides evaluate the same closed-form expression in double precision
(a handful of operations, rounding ~1e-15); any error in a sign, a factor or a parameter is ≥ 1e-3.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from towkite.model import KiteModel, KiteParameters, wrap_angle

REL = 1e-12

# A test point away from every symmetry: φ ≠ 0 (so β enters the thrust), ψ not a multiple of π/2,
# u ≠ 0 (so c̃ enters E).
THETA, PHI, PSI = 0.61, 0.23, 0.47
U, E0, V0 = 2.5, 5.3, 9.4


def hand_ode(theta, phi, psi, u, E0, v0, L=400.0, c=0.028):
    E = E0 - c * u**2                                       # (11f)
    va = v0 * E * math.cos(theta)                           # (11d)
    theta_dot = va / L * (math.cos(psi) - math.tan(theta) / E)   # (11a)
    phi_dot = -va / (L * math.sin(theta)) * math.sin(psi)        # (11b)
    psi_dot = va / L * u + phi_dot * math.cos(theta)             # (11c)
    return np.array([theta_dot, phi_dot, psi_dot])


def hand_thrust(theta, phi, u, E0, v0, A=300.0, rho=1.0, c=0.028, beta=0.0):
    E = E0 - c * u**2
    PD = rho * v0**2 / 2                                    # (11g)
    return (PD * A * math.cos(theta) ** 2 * (E + 1) * math.sqrt(E**2 + 1)   # (11h)
            * (math.cos(theta) * math.cos(beta) + math.sin(theta) * math.sin(beta) * math.sin(phi)))


def ev(fun, *args) -> np.ndarray:
    return np.asarray(fun(*args), dtype=float).ravel()


def test_ode_matches_hand_computation_at_test_point():
    model = KiteModel()
    got = ev(model.ode, [THETA, PHI, PSI], U, E0, V0)
    np.testing.assert_allclose(got, hand_ode(THETA, PHI, PSI, U, E0, V0), rtol=REL, atol=0)


def test_ode_matches_hand_computation_with_other_parameters():
    # L_T and c̃ must come from KiteParameters, not be hard-coded.
    p = KiteParameters(tether_length=250.0, c_tilde=0.05)
    got = ev(KiteModel(p).ode, [THETA, PHI, PSI], U, E0, V0)
    np.testing.assert_allclose(got, hand_ode(THETA, PHI, PSI, U, E0, V0, L=250.0, c=0.05), rtol=REL, atol=0)


def test_ode_hand_values_spelled_out():
    """Independent literal check of the first component (guards against a shared slip in hand_ode)."""
    E = 5.3 - 0.028 * 6.25                                   # 5.125
    va = 9.4 * E * math.cos(0.61)
    expected = va / 400.0 * (math.cos(0.47) - math.tan(0.61) / E)
    assert E == pytest.approx(5.125, rel=1e-15)
    assert ev(KiteModel().ode, [THETA, PHI, PSI], U, E0, V0)[0] == pytest.approx(expected, rel=REL)


def test_thrust_matches_eq_11h_beta_zero():
    model = KiteModel()
    got = ev(model.thrust, [THETA, PHI, PSI], U, E0, V0)[0]
    assert got == pytest.approx(hand_thrust(THETA, PHI, U, E0, V0), rel=REL)
    # Order of magnitude of Table II (≈ 200 kN) at a typical point: a units slip (kN vs N) would show.
    assert 1e5 < got < 1e6


@pytest.mark.parametrize("beta", [0.3, -0.7])
def test_thrust_matches_eq_11h_beta_nonzero(beta):
    p = KiteParameters(beta=beta, area=250.0, rho=1.2)
    got = ev(KiteModel(p).thrust, [THETA, PHI, PSI], U, E0, V0)[0]
    expected = hand_thrust(THETA, PHI, U, E0, V0, A=250.0, rho=1.2, beta=beta)
    assert got == pytest.approx(expected, rel=REL)
    # β really enters: the β = 0 value differs by far more than the tolerance.
    assert abs(expected - hand_thrust(THETA, PHI, U, E0, V0, A=250.0, rho=1.2)) > 1e-3 * abs(expected)


def test_thrust_does_not_depend_on_psi_and_is_even_in_u():
    model = KiteModel()
    a = ev(model.thrust, [THETA, PHI, 0.1], U, E0, V0)[0]
    b = ev(model.thrust, [THETA, PHI, 2.9], -U, E0, V0)[0]
    assert a == pytest.approx(b, rel=REL)


def test_height_eq_13():
    for theta, phi in [(THETA, PHI), (0.3, -1.0), (1.2, 0.0)]:
        got = ev(KiteModel().height, [theta, phi, 0.9])[0]
        assert got == pytest.approx(400.0 * math.sin(theta) * math.cos(phi), rel=REL)
    got = ev(KiteModel(KiteParameters(tether_length=123.0)).height, [THETA, PHI, 0.0])[0]
    assert got == pytest.approx(123.0 * math.sin(THETA) * math.cos(PHI), rel=REL)


def test_glide_ratio_eq_11f():
    model = KiteModel()
    assert model.glide_ratio(3.0, 5.0) == pytest.approx(5.0 - 0.028 * 9.0, rel=REL)
    assert model.glide_ratio(-3.0, 5.0) == pytest.approx(model.glide_ratio(3.0, 5.0), rel=REL)
    assert model.glide_ratio(0.0, 4.2) == 4.2
    assert KiteModel(KiteParameters(c_tilde=0.1)).glide_ratio(2.0, 5.0) == pytest.approx(4.6, rel=REL)


def test_kite_parameters_reject_non_positive():
    with pytest.raises(ValueError, match="tether_length"):
        KiteParameters(tether_length=0.0)
    with pytest.raises(ValueError, match="area"):
        KiteParameters(area=-1.0)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle(np.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, 7.0])),
                               [0.0, -np.pi, -np.pi, -np.pi / 2, 7.0 - 2 * np.pi], atol=1e-15)


def _reference(x0, u, E0, v0, dt):
    sol = solve_ivp(lambda t, x: hand_ode(*x, u, E0, v0), (0.0, dt), x0, method="DOP853", rtol=1e-13, atol=1e-13)
    return sol.y[:, -1]


def test_rk4_step_is_fourth_order():
    """Halving the substep divides the global error by ≈ 2⁴ = 16.

    Over dt = 3 s (large, so that the error stays far above the 1e-13 reference accuracy) the errors with
    1, 2, 4, 8 substeps must fall by a factor in [12, 20] per halving (measured: 18.6, 17.1, 16.5) —
    a third-order scheme gives ≈ 8, a fifth-order one ≈ 32.
    """
    model = KiteModel()
    x0, u, E0, v0, dt = np.array([THETA, PHI, PSI]), 1.5, 5.0, 10.0, 3.0
    ref = _reference(x0, u, E0, v0, dt)
    errors = [np.max(np.abs(ev(model.rk4_step(dt, n), x0, u, E0, v0) - ref)) for n in (1, 2, 4, 8)]
    assert errors[-1] > 1e-11, f"errors {errors} too close to the reference accuracy to measure the order"
    ratios = [errors[i] / errors[i + 1] for i in range(3)]
    for r in ratios:
        assert 12.0 < r < 20.0, f"error ratios per halving {ratios} (errors {errors}) are not ≈ 16"


def test_rk4_step_rejects_bad_arguments():
    model = KiteModel()
    with pytest.raises(ValueError):
        model.rk4_step(0.0, 1)
    with pytest.raises(ValueError):
        model.rk4_step(0.1, 0)

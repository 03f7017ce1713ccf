"""The true plant: one t_e step against an accurate reference integration with the time-varying wind."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from conftest import REPO
from towkite.model import KiteModel
from towkite.sim.plant import KitePlant, Wind, measure, plant_step_function

T_E = 0.05
#: Substeps of the configured plant (config.yaml and smoke.yaml, sim.plant_substeps).
SUBSTEPS = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["sim"]["plant_substeps"]
#: Per 0.05 s step, the plant's state error stays below 1e-8 rad against a reference integration.
TOL_RAD = 1e-8

# The fastest wind of Table I (v_A = 1 m/s, v_f = 0.15 Hz, v_m = 12 m/s) so that the time variation
# inside a step is as large as it gets; several states, inputs at and inside the bounds, several times.
WIND = Wind(v_m=12.0, v_A=1.0, v_f=0.15, v_off=1.1)
CASES = [
    # (x, u, E0, k)
    ([0.6, 0.1, 0.3], 0.0, 5.0, 0),
    ([0.45, -0.9, 2.5], 10.0, 6.0, 37),
    ([1.1, 0.7, -2.9], -10.0, 4.0, 251),
    ([0.3, 0.2, 1.6], 4.3, 4.5, 1399),
    ([1.4, -0.2, -0.8], -2.0, 5.7, 800),
]


def true_rhs(t, x, u, E0, wind: Wind):
    """Eq. (11a)–(11f) with v0(t) of eq. (11e), by hand (not from the model)."""
    theta, phi, psi = x
    v0 = wind.v_m + wind.v_A * math.sin(2 * math.pi * wind.v_f * t + wind.v_off)
    E = E0 - 0.028 * u**2
    va = v0 * E * math.cos(theta)
    phi_dot = -va / (400.0 * math.sin(theta)) * math.sin(psi)
    return [va / 400.0 * (math.cos(psi) - math.tan(theta) / E), phi_dot, va / 400.0 * u + phi_dot * math.cos(theta)]


def reference_step(x, u, E0, wind, t0, dt=T_E):
    sol = solve_ivp(true_rhs, (t0, t0 + dt), x, method="DOP853", rtol=1e-12, atol=1e-12, args=(u, E0, wind))
    assert sol.success
    return sol.y[:, -1]


@pytest.mark.parametrize("x, u, E0, k", CASES)
def test_plant_step_error_below_1e8_rad(x, u, E0, k):
    plant = KitePlant(KiteModel(), T_E, SUBSTEPS, E0, WIND)
    got = plant.step(np.array(x), u, k)
    ref = reference_step(x, u, E0, WIND, k * T_E)
    assert np.max(np.abs(got - ref)) < TOL_RAD, f"plant error {np.abs(got - ref)} rad"


def test_reference_test_detects_a_frozen_wind():
    """The 1e-8 check is sharp enough to see a plant that freezes v0 at the step's start time.

    The wind changes by up to 2π v_f v_A t_e ≈ 0.047 m/s inside one step, which moves the state by
    ≫ 1e-8 rad; so passing the test above really shows the wind is resolved inside the step.
    """
    x, u, E0, k = CASES[0]
    t0 = k * T_E
    frozen = Wind(v_m=float(WIND.speed(t0)), v_A=0.0, v_f=0.0, v_off=0.0)
    got = KitePlant(KiteModel(), T_E, SUBSTEPS, E0, frozen).step(np.array(x), u, 0)
    assert np.max(np.abs(got - reference_step(x, u, E0, WIND, t0))) > 10 * TOL_RAD


def test_plant_uses_time_of_step_k():
    """step(x, u, k) integrates over [k t_e, (k+1) t_e]: the same state at another k gives another result."""
    plant = KitePlant(KiteModel(), T_E, SUBSTEPS, 5.0, WIND)
    x = np.array([0.6, 0.1, 0.3])
    assert plant.time(20) == pytest.approx(1.0, abs=1e-15)
    a, b = plant.step(x, 1.0, 0), plant.step(x, 1.0, 20)
    np.testing.assert_allclose(b, reference_step(x, 1.0, 5.0, WIND, 1.0), atol=TOL_RAD, rtol=0)
    assert np.max(np.abs(a - b)) > 1e-6


def test_plant_step_function_matches_over_many_steps():
    """Sixty chained steps (3 s) stay within 60 × 1e-8 rad of one reference integration of the whole span."""
    E0, u = 4.6, 3.0
    plant = KitePlant(KiteModel(), T_E, SUBSTEPS, E0, WIND)
    x = np.array([0.55, -0.2, 0.9])
    x0 = x.copy()
    for k in range(60):
        x = plant.step(x, u, k)
    ref = reference_step(x0, u, E0, WIND, 0.0, dt=60 * T_E)
    assert np.max(np.abs(x - ref)) < 60 * TOL_RAD


def test_thrust_and_height_use_true_wind_at_t():
    """Thrust and height along a trajectory: true E0, v0 at each row's own time, the row's input."""
    plant = KitePlant(KiteModel(), T_E, SUBSTEPS, 5.0, WIND)
    states = np.array([[0.6, 0.2, 0.4], [0.9, -0.5, -2.0]])
    inputs, steps = np.array([2.0, -7.0]), np.array([33, 1201])
    t_f, h = plant.thrust_and_height(states, inputs, steps)
    for i in range(2):
        theta, phi, _ = states[i]
        v0 = WIND.v_m + WIND.v_A * math.sin(2 * math.pi * WIND.v_f * steps[i] * T_E + WIND.v_off)
        E = 5.0 - 0.028 * inputs[i] ** 2
        expected = 0.5 * v0**2 * 300.0 * math.cos(theta) ** 3 * (E + 1) * math.sqrt(E**2 + 1)  # β = 0
        assert t_f[i] == pytest.approx(expected, rel=1e-12)
        assert h[i] == pytest.approx(400 * math.sin(theta) * math.cos(phi), rel=1e-12)


def test_wind_speed_eq_11e():
    w = Wind(v_m=10.0, v_A=0.5, v_f=0.1, v_off=0.3)
    t = np.array([0.0, 1.0, 2.5])
    np.testing.assert_allclose(w.speed(t), 10.0 + 0.5 * np.sin(2 * np.pi * 0.1 * t + 0.3), rtol=1e-15)


def test_measurement_adds_exactly_the_given_noise():
    x = np.array([0.61, -0.27, 1.3])
    noise = np.array([0.013, -0.0071])
    y = measure(x, noise)
    assert y.shape == (2,)
    assert y[0] == x[0] + noise[0] and y[1] == x[1] + noise[1]  # exact, bit for bit
    np.testing.assert_array_equal(measure(x, np.zeros(2)), x[:2])


def test_plant_rejects_zero_substeps_and_flags_non_finite_state():
    with pytest.raises(ValueError, match="plant_substeps"):
        plant_step_function(KiteModel(), T_E, 0)
    plant = KitePlant(KiteModel(), T_E, SUBSTEPS, 5.0, WIND)
    with pytest.raises(FloatingPointError):
        plant.step(np.array([0.0, 0.0, 1.0]), 0.0, 0)  # sin θ = 0: φ̇ is singular


def test_plants_share_the_step_function_but_not_their_buffers():
    """The RK4 function is built once per model (runs of a shard share it); each plant binds its own buffers,
    so two plants stepped in turn give what each gives alone, and what the plain CasADi call gives."""
    model = KiteModel()
    a = KitePlant(model, T_E, SUBSTEPS, 4.5, WIND)
    b = KitePlant(model, T_E, SUBSTEPS, 5.5, Wind(9.0, 0.3, 0.07, 0.2))
    assert a._step is b._step
    assert KitePlant(model, T_E, SUBSTEPS + 1, 4.5, WIND)._step is not a._step
    plain = plant_step_function(model, T_E, SUBSTEPS)
    xa = xb = np.array([0.6, 0.1, 0.3])
    for k in range(50):
        ua, ub = 3.0 * math.sin(0.2 * k), -2.0
        xa_ref = np.asarray(plain(xa, ua, 4.5, k * T_E, a._wind_vec), dtype=float).ravel()
        xa, xb = a.step(xa, ua, k), b.step(xb, ub, k)
        assert xa.tobytes() == xa_ref.tobytes()
    alone = KitePlant(model, T_E, SUBSTEPS, 5.5, Wind(9.0, 0.3, 0.07, 0.2))
    x = np.array([0.6, 0.1, 0.3])
    for k in range(50):
        x = alone.step(x, -2.0, k)
    np.testing.assert_array_equal(x, xb)


def test_non_finite_plant_state_raises():
    plant = KitePlant(KiteModel(), T_E, SUBSTEPS, 5.0, WIND)
    with pytest.raises(FloatingPointError, match="step 3"):
        plant.step(np.array([np.nan, 0.1, 0.3]), 1.0, 3)

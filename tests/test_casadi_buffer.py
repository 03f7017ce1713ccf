"""Buffered CasADi evaluation (towkite.casadi_buffer): the same bits as a plain call, for the plant and the EKF map."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from towkite.casadi_buffer import BufferedFunction, dense_scatter
from towkite.model import KiteModel
from towkite.sim.ekf import ekf_transition_jacobian
from towkite.sim.plant import plant_step_function

T_E = 0.05
N_SAMPLES = 300


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """States across (and beyond) the flown range, so that every branch of the arithmetic is exercised."""
    return np.column_stack([rng.uniform(0.2, 1.4, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-6.0, 6.0, n)])


def test_plant_step_on_buffers_equals_the_plain_call_bit_for_bit():
    f = plant_step_function(KiteModel(), T_E, 10)
    fb = BufferedFunction(f)
    rng = np.random.default_rng(11)
    xs, us = _random_states(rng, N_SAMPLES), rng.uniform(-10.0, 10.0, N_SAMPLES)
    for x, u in zip(xs, us):
        E0, t0 = rng.uniform(4.0, 6.0), rng.integers(0, 1400) * T_E
        wind = np.array([rng.uniform(8, 12), rng.uniform(0, 1), rng.uniform(0.05, 0.15), rng.uniform(0, 2 * np.pi)])
        plain = np.asarray(f(x, float(u), E0, t0, wind), dtype=float).ravel()
        fb.args[0][:] = x
        fb.args[1][0], fb.args[2][0], fb.args[3][0] = u, E0, t0
        fb.args[4][:] = wind
        fb()
        np.testing.assert_array_equal(fb.res[0], plain)
        assert fb.res[0].tobytes() == plain.tobytes()  # also the sign of zeros


def test_ekf_map_and_sparse_jacobian_on_buffers_equal_the_plain_call():
    """F has structural zeros: scattered into a dense C-ordered matrix it is numpy.asarray(DM) exactly."""
    f = ekf_transition_jacobian(KiteModel(), T_E)
    assert not f.sparsity_out(1).is_dense()  # the scatter is exercised
    fb = BufferedFunction(f)
    index = dense_scatter(f.sparsity_out(1))
    rng = np.random.default_rng(12)
    for x in _random_states(rng, N_SAMPLES):
        xa = np.r_[x, rng.uniform(3.0, 7.0), rng.uniform(5.0, 15.0)]
        u = float(rng.uniform(-10.0, 10.0))
        x_plain, F_plain = (np.asarray(r, dtype=float) for r in f(xa, u))
        fb.args[0][:] = xa
        fb.args[1][0] = u
        fb()
        F = np.zeros((5, 5))
        F[index] = fb.res[1]
        assert fb.res[0].tobytes() == x_plain.ravel().tobytes()
        assert F.flags["C_CONTIGUOUS"] and F_plain.flags["C_CONTIGUOUS"]
        assert F.tobytes() == F_plain.tobytes()


def test_results_are_overwritten_and_inputs_kept_between_calls():
    x = ca.SX.sym("x", 2)
    y = ca.SX.sym("y")
    fb = BufferedFunction(ca.Function("f", [x, y], [x * y, ca.sum1(x)]))
    assert [a.shape for a in fb.args] == [(2,), (1,)] and [r.shape for r in fb.res] == [(2,), (1,)]
    fb.args[0][:] = [2.0, 3.0]
    fb.args[1][0] = 4.0
    fb()
    np.testing.assert_array_equal(fb.res[0], [8.0, 12.0])
    fb.args[1][0] = -1.0  # only y changes; x stays bound
    fb()
    np.testing.assert_array_equal(fb.res[0], [-2.0, -3.0])
    assert fb.res[1][0] == 5.0


@pytest.mark.parametrize("shape", [(3, 3), (5, 2)])
def test_dense_scatter_follows_casadi_nonzero_order(shape):
    rng = np.random.default_rng(3)
    dense = rng.standard_normal(shape) * (rng.random(shape) < 0.5)
    dm = ca.sparsify(ca.DM(dense))
    assert dm.nnz() < dense.size  # a real pattern
    rows, cols = dense_scatter(dm.sparsity())
    out = np.zeros(shape)
    out[rows, cols] = np.asarray(dm.nonzeros())
    np.testing.assert_array_equal(out, np.asarray(dm.full()))

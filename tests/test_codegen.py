"""Generated C of the EKF and the network against their Python references (host gcc build of the same C).

The network fixtures run twice: on [θ̂, φ̂, ψ̂] (x3) and on [θ̂, φ̂, ψ̂, u_prev] (x3u, the deployed
features).
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from towkite.embedded.ekf_codegen import (
    N_TRI,
    check_single_precision,
    ekf_functions,
    pack_tri,
    to_single_precision,
    unpack_tri,
)
from towkite.embedded.firmware import HostFirmware, build_host_library, prepare_sources
from towkite.embedded.network_codegen import write_network_header
from towkite.embedded.protocol import crc16
from towkite.embedded.quantize import mlp_forward_q
from towkite.model import KiteModel
from towkite.paper import EKF as PAPER_EKF
from towkite.policy.network import folded_layers, forward, random_weights, validate_weights
from towkite.sim.ekf import KiteEKF, ekf_transition_jacobian

FIRMWARE_SRC = Path(__file__).resolve().parents[1] / "firmware"
EKF_Q, EKF_R, EKF_P0, T_E = PAPER_EKF["Q"], PAPER_EKF["R"], PAPER_EKF["P0"], PAPER_EKF["t_e"]


@pytest.fixture(scope="module", params=[False, True], ids=["x3", "x3u"])
def weights(request) -> dict:
    return random_weights(n_hidden_layers=6, width=10, with_u_prev=request.param, seed=3)


@pytest.fixture(scope="module")
def gen_dir(tmp_path_factory, weights):
    return prepare_sources(tmp_path_factory.mktemp("codegen"), weights, PAPER_EKF)


@pytest.fixture(scope="module")
def host_fw(tmp_path_factory, gen_dir) -> HostFirmware:
    if shutil.which("gcc") is None:
        pytest.skip("host gcc not installed")
    return HostFirmware(build_host_library(FIRMWARE_SRC, gen_dir, tmp_path_factory.mktemp("hostlib")))


def torch_reference(w: dict) -> torch.nn.Module:
    """The torch network of a weights.json (float64), with its input and output scaling."""
    layers = []
    for i, layer in enumerate(w["layers"]):
        W = torch.tensor(layer["W"], dtype=torch.float64)
        lin = torch.nn.Linear(W.shape[1], W.shape[0]).double()
        with torch.no_grad():
            lin.weight.copy_(W)
            lin.bias.copy_(torch.tensor(layer["b"], dtype=torch.float64))
        layers.append(lin)
        if i < len(w["layers"]) - 1:
            layers.append(torch.nn.Tanh())
    net = torch.nn.Sequential(*layers)
    mean = torch.tensor(w["input_mean"], dtype=torch.float64)
    std = torch.tensor(w["input_std"], dtype=torch.float64)

    class Scaled(torch.nn.Module):
        def forward(self, x):
            out = net((x - mean) / std)[:, 0] * w["output_std"] + w["output_mean"]
            return torch.clamp(out, -w["u_max"], w["u_max"])

    return Scaled()


def random_features(n: int, seed: int, n_in: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cols = [rng.uniform(0.1, 1.5, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-np.pi, np.pi, n),
            rng.uniform(-10, 10, n)][:n_in]
    return np.column_stack(cols).astype(np.float32).astype(float)


def test_generated_c_is_single_precision(gen_dir):
    for name in ("ekf_model.c", "ekf_model.h"):
        check_single_precision((gen_dir / name).read_text(), name)
    assert "sinf(" in (gen_dir / "ekf_model.c").read_text()
    with pytest.raises(ValueError, match="double-precision"):
        check_single_precision("a = sin(x);")
    assert to_single_precision("y = cos(a)+tan(b)+casadi_sq(c);") == "y = cosf(a)+tanf(b)+casadi_sq(c);"


def test_packed_triangle_roundtrip():
    A = np.random.default_rng(0).normal(size=(5, 5))
    P = A @ A.T
    assert pack_tri(P).shape == (N_TRI,)
    np.testing.assert_array_equal(unpack_tri(pack_tri(P)), P)


def test_symbolic_ekf_equals_python_ekf_in_float64():
    """The generated functions' math (evaluated by CasADi in float64) is the Python EKF's: x⁺ = x + Δx with
    ``ekf_pred``'s angle increment and ``ekf_upd``'s correction of the innovation y − x[:2]."""
    model = KiteModel()
    _, pred, upd = ekf_functions(model, T_E, EKF_Q, EKF_R)
    x0 = np.array([0.6, 0.1, 0.3, 5.0, 10.0])
    ekf = KiteEKF(model, T_E, EKF_Q, EKF_R, EKF_P0, x0)
    x, p = x0.copy(), pack_tri(np.diag(EKF_P0))
    for k, (u, y) in enumerate([(0.0, [0.61, 0.09]), (1.5, [0.62, 0.1]), (-2.0, [0.6, 0.12])]):
        if k > 0:
            ekf.predict(u)
            dx, p = (np.asarray(v).ravel() for v in pred(x, p, u))
            x = x + np.r_[dx, 0.0, 0.0]
        ekf.update(np.array(y))
        dx, p = (np.asarray(v).ravel() for v in upd(p, np.asarray(y) - x[:2]))
        x = x + dx
        np.testing.assert_allclose(x, ekf.x, atol=1e-12)
        np.testing.assert_allclose(unpack_tri(p), ekf.P, atol=1e-12)


def test_ekf_fF_matches_model_jacobian():
    model = KiteModel()
    fF_gen = ekf_functions(model, T_E, EKF_Q, EKF_R)[0]
    fF = ekf_transition_jacobian(model, T_E)
    xa, u = np.array([0.5, -0.2, 1.0, 4.5, 9.0]), 2.0
    xn, F = fF(xa, u)
    xg, Fg = fF_gen(xa, u)
    np.testing.assert_allclose(np.asarray(xg).ravel(), np.asarray(xn).ravel(), atol=1e-14)
    np.testing.assert_allclose(np.asarray(Fg).reshape(5, 5, order="F"), np.asarray(F), atol=1e-14)


def test_float_network_equals_torch_on_10000_inputs(host_fw, weights):
    F = random_features(10_000, seed=11, n_in=len(weights["features"]))
    with torch.no_grad():
        ref = torch_reference(weights)(torch.tensor(F)).numpy()
    np.testing.assert_allclose(forward(weights, F, clip=True), ref, atol=1e-12)
    c = host_fw.nn(F)
    assert np.max(np.abs(c - ref)) <= 1e-4, np.max(np.abs(c - ref))


def test_rational_tanh_accuracy(host_fw):
    x = np.linspace(-12.0, 12.0, 48_001).astype(np.float32).astype(float)
    assert np.max(np.abs(host_fw.tanh(x) - np.tanh(x))) < 1e-6


def test_fixed_point_network_matches_its_integer_model_and_stays_near_float(host_fw, weights):
    F = random_features(2000, seed=5, n_in=len(weights["features"]))
    q = host_fw.nn(F, fixed=True)
    np.testing.assert_allclose(q, mlp_forward_q(weights, F), atol=2e-6)
    assert np.max(np.abs(q - forward(weights, F, clip=True))) < 0.05


def test_generator_rejects_bad_networks(tmp_path, weights):
    """The generator checks a network with the one weights.json contract (towkite.policy.network)."""
    bad = copy.deepcopy(weights)
    bad["format"] = "keras"
    with pytest.raises(ValueError, match="format"):
        write_network_header(bad, tmp_path / "nn_weights.h")
    bad = copy.deepcopy(weights)
    bad["layers"][1]["W"] = [[0.0] * 3] * 10
    with pytest.raises(ValueError, match="layer 1"):
        validate_weights(bad)
    assert not (tmp_path / "nn_weights.h").exists()


def test_networks_reject_non_finite_features(host_fw, weights):
    """NaN or infinity in: an error (rc != 0), never a saturated u; tanh passes NaN through."""
    n = len(weights["features"])
    good = [0.6, 0.1, 0.3, 1.0][:n]
    for fixed in (False, True):
        rc, u = host_fw.nn_call(good, fixed)
        assert rc == 0 and np.isfinite(u)
        for i in range(n):
            for bad in (np.nan, np.inf, -np.inf):
                row = list(good)
                row[i] = bad
                rc, u = host_fw.nn_call(row, fixed)
                assert rc != 0 and np.isnan(u), (fixed, i, bad, rc, u)
    t = host_fw.tanh(np.array([np.nan, np.inf, -np.inf]))
    assert np.isnan(t[0]) and t[1] == pytest.approx(1.0, abs=1e-6) and t[2] == pytest.approx(-1.0, abs=1e-6)


def test_node_step_refuses_a_network_that_overflowed_to_nan(host_fw, weights):
    """A finite but huge estimate whose first layer overflows to inf − inf = NaN: node_step fails (main.c
    answers NACK_BAD_VALUE) and keeps the previous input instead of acting on a saturated one."""
    W0 = folded_layers(weights)[0][0]
    j = next(j for j in range(W0.shape[0]) if min(abs(W0[j, 0]), abs(W0[j, 1])) > 2.5)
    big = 3e38  # the update halves it (P0 ≈ R): x̂ ≈ 1.5e38, finite, but |w x̂| > FLT_MAX
    x0 = [big, -np.sign(W0[j, 0] * W0[j, 1]) * big, 0.3, 5.0, 10.0]
    host_fw.reset(x0)
    with pytest.raises(FloatingPointError, match="step 0"):
        host_fw.step(0, [0.6, 0.1], True)
    x_hat = np.array(host_fw.lib.ekf_state()[:5], dtype=float)
    assert np.all(np.isfinite(x_hat)) and abs(x_hat[0]) > 1e38  # the EKF was fine: the network refused
    assert host_fw.nn_call(list(x_hat[:3]) + [0.0] * (len(weights["features"]) - 3))[0] != 0
    host_fw.reset([0.6, 0.1, 0.3, 5.0, 10.0])
    u, _, _ = host_fw.step(0, [0.6, 0.1], True)
    assert np.isfinite(u)


def test_crc16_is_ccitt_false_in_python_and_in_c(host_fw):
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value
    rng = np.random.default_rng(1)
    for n in (0, 1, 13, 55):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert host_fw.crc16(data) == crc16(data)
    assert host_fw.crc16(b"123456789") == 0x29B1


def test_generated_headers_are_written_atomically(tmp_path, weights, monkeypatch):
    """A write that fails midway leaves the previous header intact and no temporary file behind."""
    import towkite.artifacts

    path = tmp_path / "nn_weights.h"
    write_network_header(weights, path)
    before = path.read_text()
    other = random_weights(with_u_prev=len(weights["features"]) == 4, seed=99)

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(towkite.artifacts.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_network_header(other, path)
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nn_weights.h"]


def ekf_run_inputs(steps: int, seed: int, u_mean: float = 0.0, u_amp: float = 3.0, E0: float = 5.2,
                   v0: float = 9.5):
    """y and u sequences of a run of the true plant (noise σ = 0.01 rad) under a smooth input.

    u = u_mean + u_amp sin(2π t / 8 s); the plant has the given E0 [-] and wind v0 [m/s].
    """
    model = KiteModel()
    plant = model.rk4_step(T_E, 10)
    rng = np.random.default_rng(seed)
    x = np.array([0.6, 0.1, 0.4])
    ys, us = [], []
    for k in range(steps):
        ys.append(x[:2] + rng.normal(0, 0.01, 2))
        u = u_mean + u_amp * np.sin(2 * np.pi * k * T_E / 8.0)
        us.append(u)
        x = np.asarray(plant(x, u, E0, v0)).ravel()
    return np.array(ys), np.array(us)


def c_and_python_ekf(host_fw, ys: np.ndarray, us: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Estimates (n, 5) of the host-built C EKF and of the Python EKF on the same sequence (predict with the
    previous step's u, then update), asserting that the C filter's P stays positive definite."""
    ekf = KiteEKF(KiteModel(), T_E, EKF_Q, EKF_R, EKF_P0, x0)
    lib = host_fw.lib
    lib.ekf_reset(host_fw._f32(x0))
    x_c, x_py = np.empty((len(ys), 5)), np.empty((len(ys), 5))
    for k in range(len(ys)):
        if k > 0:
            ekf.predict(us[k - 1])
            lib.ekf_predict(float(us[k - 1]))
        ekf.update(ys[k])
        assert lib.ekf_update(host_fw._f32(ys[k])) == 0
        x_c[k] = lib.ekf_state()[:5]
        x_py[k] = ekf.x
        P = unpack_tri(host_fw.covariance_tri())
        assert np.all(np.linalg.eigvalsh(P) > 0), f"P lost positive definiteness at step {k}"
    return x_c, x_py


def test_c_ekf_tracks_python_ekf_over_20s(host_fw):
    ys, us = ekf_run_inputs(400, seed=2)
    x_c, x_py = c_and_python_ekf(host_fw, ys, us, np.array([0.62, 0.08, 0.4, 5.0, 10.0]))
    worst = float(np.max(np.abs(x_c - x_py)))
    assert worst <= 1e-3, worst


def test_c_ekf_replays_70s_of_a_looping_kite_within_1e_4(host_fw):
    """1,400 steps with the kite looping (|φ|, |ψ| up to about 20 rad) and v0 estimated from 10 towards
    12 m/s: the float32 C EKF stays within the replay target (1e-4, absolute, every state) of the float64
    Python EKF. With the state stored as plain floats the rounding of the large angles drove v0_hat
    1.7e-4 m/s away; the two-float state (firmware/src/ekf.c) keeps it near 2e-5, the floor set by the
    float32 measurements."""
    ys, us = ekf_run_inputs(1400, seed=1, u_mean=-4.0, u_amp=0.5, E0=5.0, v0=12.0)
    x_c, x_py = c_and_python_ekf(host_fw, ys, us, np.array([0.62, 0.08, 0.4, 5.0, 10.0]))
    assert np.max(np.abs(x_py[:, 1:3])) > 15.0  # the large angles are what the test is about
    per_state = np.max(np.abs(x_c - x_py), axis=0)
    assert np.all(per_state <= 1e-4), dict(zip(("theta", "phi", "psi", "E0", "v0"), per_state.tolist()))

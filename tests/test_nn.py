"""The network: its definition, training, export, loading and the numpy controller (towkite.policy)."""

import json

import numpy as np
import pandas as pd
import pytest
import torch

from towkite.model import wrap_angle
from towkite.policy.controller import NetworkController
from towkite.policy.dataset import build_pairs, split_by_run
from towkite.policy.network import feature_vector, folded_layers, forward, load_weights, random_weights
from towkite.policy.training import MLP, ScaledLossGradient, TrainConfig, load_model, save_artifacts, train_model

torch.set_num_threads(1)

#: Validation MSE the synthetic fit must reach [u²]; the target's variance is about 10 u².
SYNTHETIC_VAL_MSE = 1e-2


def synthetic_frame(n_runs: int = 8, per_run: int = 250, seed: int = 0) -> pd.DataFrame:
    """2,000 controller rows from ``n_runs`` runs with u = 5 tanh(θ − φ) + ψ (ψ inside [-π, π))."""
    rng = np.random.default_rng(seed)
    n = n_runs * per_run
    th, ph, ps = rng.uniform(0.3, 1.2, n), rng.uniform(-1, 1, n), rng.uniform(-np.pi, np.pi, n)
    return pd.DataFrame({
        "campaign": "syn", "run": np.repeat(np.arange(n_runs), per_run),
        "theta_hat": th, "phi_hat": ph, "psi_hat": ps, "u_prev": rng.uniform(-10, 10, n),
        "u": 5 * np.tanh(th - ph) + ps, "ctrl": True, "status": "ok",
    })


FAST = TrainConfig(features="x3", layers=6, width=10, lr=1e-2, batch_size=128, max_epochs=80,
                   patience=20, val_fraction=0.25, seed=1, u_max=10.0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    pairs = build_pairs(synthetic_frame(), "x3")
    result = train_model(pairs, FAST)
    out = tmp_path_factory.mktemp("models") / "syn"
    paths = save_artifacts(result, out)
    return pairs, result, paths


def test_training_reaches_stated_validation_error(trained):
    _, result, _ = trained
    m = result.metrics
    assert m["val_mse_u2"] < SYNTHETIC_VAL_MSE, m
    pairs, _, _ = trained
    _, val = split_by_run(pairs.group, FAST.val_fraction, FAST.seed)
    assert m["n_train"] + m["n_val"] == 2000 and m["n_val_runs"] == len(set(pairs.group[val])) >= 1
    assert result.best_epoch == int(np.argmin(result.val_loss)) + 1   # best weights restored


def test_metrics_json_matches_recomputation(trained):
    pairs, _, paths = trained
    m = json.loads(paths["metrics.json"].read_text())
    _, val = split_by_run(pairs.group, FAST.val_fraction, FAST.seed)
    err = load_model(paths["model.pt"]).predict(pairs.x[val]) - pairs.u[val]
    assert m["val_mse_u2"] == pytest.approx(np.mean(err**2), rel=1e-9)
    assert m["val_max_abs_error"] == pytest.approx(np.max(np.abs(err)), rel=1e-9)
    assert m["features"] == "x3" and m["n_excluded_failed"] == 0
    written = {p.name for p in paths["model.pt"].parent.iterdir()}
    assert {"model.pt", "weights.json", "metrics.json", "loss.png"} <= written
    assert not [p for p in paths["model.pt"].parent.iterdir() if ".tmp" in p.name]


def test_saved_artifacts_are_the_same_bytes_for_the_same_network(trained, tmp_path):
    """model.pt and weights.json depend on the network only, not on the temporary name they were written under."""
    _, result, paths = trained
    again = save_artifacts(result, tmp_path / "again")
    for name in ("model.pt", "weights.json", "metrics.json"):
        assert again[name].read_bytes() == paths[name].read_bytes(), name


def test_export_round_trip_torch_vs_numpy(trained):
    _, result, paths = trained
    rng = np.random.default_rng(5)
    x = np.column_stack([rng.uniform(0.2, 1.4, 500), rng.uniform(-1.5, 1.5, 500), rng.uniform(-np.pi, np.pi, 500)])
    ref = result.model.predict(x)
    ctrl = NetworkController(paths["weights.json"])
    np.testing.assert_allclose(ctrl.forward(x), ref, atol=1e-5, rtol=0)
    per_call = np.array([ctrl.control(np.r_[xi, 5.0, 10.0], 0.0).u for xi in x])
    np.testing.assert_allclose(per_call, ref, atol=1e-5, rtol=0)
    np.testing.assert_allclose(load_model(paths["model.pt"]).predict(x), ref, atol=0, rtol=0)
    # ψ̂ outside [-π, π) is wrapped by the controller, as the NMPC wraps it
    shifted = x.copy()
    shifted[:, 2] += 2 * np.pi
    np.testing.assert_allclose(ctrl.forward(shifted), ref, atol=1e-5, rtol=0)


def test_training_is_deterministic():
    pairs = build_pairs(synthetic_frame(n_runs=4, per_run=50), "x3u")
    cfg = TrainConfig(features="x3u", layers=2, width=5, lr=1e-3, max_epochs=3, patience=3, batch_size=16, seed=7,
                      val_fraction=0.25, u_max=10.0)
    a, b = train_model(pairs, cfg), train_model(pairs, cfg)
    for (ka, va), (kb, vb) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    assert a.val_loss == b.val_loss


@pytest.mark.parametrize("n_in, layers, width, batch", [(3, 6, 10, 128), (4, 2, 5, 7), (3, 1, 1, 1)])
def test_written_out_gradients_equal_autograd_bit_for_bit(n_in, layers, width, batch):
    """The training's backward pass without autograd: the loss and every gradient are autograd's to the bit,
    and so are the weights after Adam steps on them (a whole run of steps, a last short batch included)."""
    rng = np.random.default_rng(n_in + layers + batch)
    n = 5 * batch + max(1, batch // 3)
    x = rng.normal(size=(n, n_in))
    u = np.tanh(x @ rng.normal(size=n_in)) + 0.01 * rng.normal(size=n)
    torch.manual_seed(layers)
    ref = MLP(n_in, layers, width, tuple("abcd"[:n_in]), 10.0)
    ref.set_scaling(x, u)
    ours = MLP(n_in, layers, width, tuple("abcd"[:n_in]), 10.0)
    ours.load_state_dict(ref.state_dict())
    start_weight = ref.out.weight.detach().clone()
    z, y = ref.scale_x(torch.as_tensor(x)).detach(), ref.scale_u(torch.as_tensor(u)).detach()
    opt_ref = torch.optim.Adam(ref.parameters(), lr=1e-2, fused=True)
    params = list(ours.parameters())
    opt_ours = torch.optim.Adam(params, lr=1e-2, fused=True)
    loss_gradient = ScaledLossGradient(ours)
    for _ in range(2):
        for start in range(0, n, batch):
            zb, yb = z[start : start + batch], y[start : start + batch]
            opt_ref.zero_grad(set_to_none=True)
            loss_ref = torch.mean((ref.forward_scaled(zb) - yb) ** 2)
            loss_ref.backward()
            loss, grads = loss_gradient(zb, yb)
            assert torch.equal(loss, loss_ref.detach())
            assert [g.shape for g in grads] == [p.shape for p in params]
            for p, g in zip(ref.parameters(), grads, strict=True):
                assert torch.equal(p.grad, g), (p.shape, float((p.grad - g).abs().max()))
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            opt_ref.step()
            opt_ours.step()
    for (name, a), b in zip(ref.state_dict().items(), ours.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert not torch.equal(ours.out.weight, start_weight)  # the steps moved the weights


def test_training_from_an_initial_network_keeps_its_scalings_and_starts_from_its_fit(trained):
    """``init``: the fine-tuned network starts where the initial one ended: its scalings are kept (not refitted
    to the new pairs) and its first epoch's validation loss is that of a trained network, not of seeded weights."""
    _, first, _ = trained
    shifted = synthetic_frame(seed=3)
    shifted["u"] = shifted["u"] + 0.5  # new labels: the same law, moved
    pairs = build_pairs(shifted, "x3")
    cfg = TrainConfig(**{**FAST.__dict__, "max_epochs": 5, "patience": 5})
    tuned = train_model(pairs, cfg, init=first.model)
    cold = train_model(pairs, cfg)
    for name in ("input_mean", "input_std", "output_mean", "output_std"):
        assert torch.equal(tuned.model.state_dict()[name], first.model.state_dict()[name])
    assert not torch.equal(cold.model.state_dict()["output_mean"], first.model.state_dict()["output_mean"])
    assert tuned.val_loss[0] < 0.2 * cold.val_loss[0], (tuned.val_loss[0], cold.val_loss[0])
    wrong = TrainConfig(**{**FAST.__dict__, "width": 7})
    with pytest.raises(ValueError, match="initial network"):
        train_model(pairs, wrong, init=first.model)


def constant_weights(value: float, features=("theta_hat", "phi_hat", "psi_hat", "u_prev")) -> dict:
    n_in = len(features)
    return {"format": "towkite-mlp-1", "features": list(features), "wrap_psi": True, "activation": "tanh",
            "input_mean": [0.0] * n_in, "input_std": [1.0] * n_in, "output_mean": value, "output_std": 2.0,
            "u_max": 10.0, "layers": [{"W": [[0.0] * n_in] * 3, "b": [0.0] * 3}, {"W": [[0.0] * 3], "b": [0.0]}]}


@pytest.mark.parametrize("value, expected", [(50.0, 10.0), (-50.0, -10.0), (3.5, 3.5)])
def test_controller_clips_at_u_max(value, expected):
    ctrl = NetworkController(constant_weights(value))
    out = ctrl.control(np.array([0.5, 0.1, 0.2, 5.0, 10.0]), 1.0)
    assert out.u == expected and out.status == "ok" and out.solve_s >= 0.0
    np.testing.assert_array_equal(ctrl.forward(np.zeros((4, 4))), expected)
    assert ctrl.forward(np.zeros((1, 4)), clip=False)[0] == value


def test_controller_uses_u_prev_with_x3u():
    w = constant_weights(0.0)
    w["layers"] = [{"W": [[0.0, 0.0, 0.0, 0.1]], "b": [0.0]}, {"W": [[1.0]], "b": [0.0]}]
    ctrl = NetworkController(w)
    x_hat = np.array([0.5, 0.1, 0.2, 5.0, 10.0])
    for u_prev in (-3.0, 0.0, 4.0):
        assert ctrl.control(x_hat, u_prev).u == pytest.approx(2.0 * np.tanh(0.1 * u_prev), abs=1e-14)


def test_corrupted_model_pt_names_the_file(tmp_path):
    bad = tmp_path / "nn_x" / "model.pt"
    bad.parent.mkdir()
    bad.write_bytes(np.random.default_rng(0).bytes(512))
    with pytest.raises(ValueError, match=r"nn_x/model\.pt.*not a towkite model state.*retrain"):
        load_model(bad)


def test_mismatched_model_pt_names_the_file(tmp_path):
    model = MLP(3, 2, 4, ("theta_hat", "phi_hat", "psi_hat"), 10.0)
    state = {"format": "towkite-mlp-1", "n_in": 3, "layers": 2, "width": 5,   # width does not fit the tensors
             "features": list(model.features), "wrap_psi": True, "u_max": 10.0, "state_dict": model.state_dict()}
    path = tmp_path / "model.pt"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"model\.pt: not a towkite model state"):
        load_model(path)
    torch.save({"something": torch.zeros(2)}, path)
    with pytest.raises(ValueError, match=r"model\.pt: not a towkite model state.*format"):
        load_model(path)


def test_truncated_weights_json_names_the_file(tmp_path, trained):
    _, _, paths = trained
    text = paths["weights.json"].read_text()
    bad = tmp_path / "nn_y" / "weights.json"
    bad.parent.mkdir()
    bad.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"nn_y/weights\.json: not valid JSON"):
        NetworkController(bad)
    w = json.loads(text)
    w["layers"][1]["W"] = w["layers"][1]["W"][:-1]                  # shapes no longer chain
    bad.write_text(json.dumps(w))
    with pytest.raises(ValueError, match=r"nn_y/weights\.json: not a towkite-mlp-1 weights file \(layer 1"):
        load_weights(bad)


def test_config_checks():
    settings = {"layers": 6, "width": 10, "features": "x3u", "lr": 1e-3, "batch_size": 256, "max_epochs": 2000,
                "patience": 100, "val_fraction": 0.2, "seed": 0, "u_max": 10.0}
    with pytest.raises(ValueError, match="train.layers"):
        TrainConfig(**{**settings, "layers": 0})
    with pytest.raises(ValueError, match="unknown training settings"):
        TrainConfig.from_mapping({"layers": 6, "widht": 10})
    with pytest.raises(ValueError, match=r"missing training settings \['u_max'\]"):
        TrainConfig.from_mapping({k: v for k, v in settings.items() if k != "u_max"})
    assert TrainConfig.from_mapping({**settings, "campaign": "train_eta0", "features": "x3"}).features == "x3"


@pytest.mark.parametrize("with_u_prev", [False, True], ids=["x3", "x3u"])
def test_folded_layers_are_the_forward_pass(with_u_prev):
    """The folded network (per-call controller, generated C) is the contract's forward pass to rounding."""
    w = random_weights(with_u_prev=with_u_prev, seed=4)
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.uniform(0.2, 1.4, 300), rng.uniform(-1.5, 1.5, 300), rng.uniform(-np.pi, np.pi, 300),
                         rng.uniform(-10, 10, 300)])[:, : len(w["features"])]
    z = x
    layers = folded_layers(w)
    for W, b in layers[:-1]:
        z = np.tanh(z @ W.T + b)
    W, b = layers[-1]
    np.testing.assert_allclose((z @ W.T + b)[:, 0], forward(w, x, clip=False), atol=1e-12, rtol=0)
    ctrl = NetworkController(w)
    per_call = [ctrl.control(np.r_[xi[:3], 5.0, 10.0], xi[3] if with_u_prev else 0.0).u for xi in x]
    np.testing.assert_allclose(per_call, forward(w, x, clip=True), atol=1e-12, rtol=0)


def test_feature_vector_wraps_psi_with_wrap_angle():
    x_hat = np.array([0.5, -0.2, 7.5, 5.0, 10.0])
    np.testing.assert_array_equal(feature_vector(("theta_hat", "phi_hat", "psi_hat", "u_prev"), True, x_hat, 3.0),
                                  [0.5, -0.2, wrap_angle(7.5), 3.0])
    np.testing.assert_array_equal(feature_vector(("theta_hat", "phi_hat", "psi_hat"), False, x_hat, 3.0),
                                  [0.5, -0.2, 7.5])

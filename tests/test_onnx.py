"""The network as ONNX (towkite.policy.onnx_graph): onnxruntime and CasADi (do-mpc's conversion) against torch.

The graph must give the controller's u [-] to 1e-5 on 10,000 random network inputs from the box the estimates
live in (the NMPC's state box, and |u_prev| <= u_max for x3u), clipped outputs included; ψ̂ is wrapped by the
caller, as the controller does; the bytes depend on the weights only.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")

from towkite.model import STATE_LOWER, STATE_UPPER, wrap_angle  # noqa: E402
from towkite.policy.controller import NetworkController  # noqa: E402
from towkite.policy.network import FEATURE_SETS  # noqa: E402
from towkite.policy.onnx_graph import (  # noqa: E402
    INPUT_NAME,
    IR_VERSION,
    OPERATORS,
    OPSET,
    OUTPUT_NAME,
    network_graph,
    onnx_bytes,
    write_onnx,
)
from towkite.policy.training import MLP, export_weights, load_model  # noqa: E402

#: The agreement asked of every route against torch [-].
TOLERANCE = 1e-5
SAMPLES = 10_000
U_MAX = 10.0


def network_inputs(n_in: int, n: int = SAMPLES, seed: int = 0) -> np.ndarray:
    """``n`` random network inputs: [θ̂, φ̂, ψ̂] uniform in the NMPC's state box (ψ̂ in [-π, π)), u_prev in ±u_max."""
    rng = np.random.default_rng(seed)
    lower = np.r_[STATE_LOWER, -U_MAX][:n_in]
    upper = np.r_[STATE_UPPER, U_MAX][:n_in]
    x = rng.uniform(lower, upper, size=(n, n_in))
    x[:, 2] = wrap_angle(x[:, 2])
    return x


def torch_network(features: str, seed: int = 0) -> MLP:
    """A 6 x 10 MLP from torch's seeded initial weights (hidden weights x 2.5, so that the map bends), its output
    scaling set so that the inputs' 5 % and 95 % output quantiles land at ∓12: both ends of the clip are reached."""
    torch.manual_seed(seed)
    cols = FEATURE_SETS[features]
    model = MLP(len(cols), 6, 10, cols, U_MAX)
    x = network_inputs(len(cols), 2000, seed + 1)
    model.set_scaling(x, np.zeros(len(x)))  # input scaling from the inputs
    with torch.no_grad():
        for layer in model.hidden:
            layer.weight.mul_(2.5)
        low, high = np.quantile(model.forward_scaled(model.scale_x(torch.as_tensor(x))).numpy(), [0.05, 0.95])
        model.output_std.fill_(24.0 / (high - low))
        model.output_mean.fill_(-12.0 * (high + low) / (high - low))
    model.eval()
    return model


def run_onnx(model_bytes: bytes, x: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    (u,) = session.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(x, dtype=np.float64)})
    assert u.shape == (len(x), 1) and u.dtype == np.float64
    return u[:, 0]


@pytest.mark.parametrize("features", ["x3", "x3u"])
def test_onnxruntime_gives_the_torch_networks_u(features):
    model = torch_network(features)
    weights = export_weights(model)
    x = network_inputs(model.n_in)
    reference = model.predict(x)  # torch: clip(N(x), -u_max, u_max)
    u = run_onnx(onnx_bytes(weights), x)
    clipped = np.abs(reference) >= U_MAX
    assert 0.05 < clipped.mean() < 0.5, clipped.mean()  # both branches of the clip are exercised
    err = float(np.max(np.abs(u - reference)))
    print(f"ONNX (onnxruntime) vs torch, {features}: max |du| = {err:.3g} over {len(x)} inputs, "
          f"{int(clipped.sum())} clipped")
    assert err <= TOLERANCE
    assert float(np.max(np.abs(u[clipped] - reference[clipped]))) <= TOLERANCE
    assert np.all(np.abs(u) <= U_MAX + 1e-12)


def test_the_graph_expects_the_wrapped_psi_as_the_controller_wraps_it():
    """The controller wraps ψ̂ into [-π, π) itself; the graph takes the wrapped angle (its metadata says so): on
    unwrapped estimates, ONNX of wrap(ψ̂) is the controller's u, ONNX of the raw ψ̂ is not."""
    model = torch_network("x3", seed=4)
    weights = export_weights(model)
    rng = np.random.default_rng(5)
    x_hat = np.column_stack([network_inputs(3, seed=6)[:, :2], rng.uniform(-3 * np.pi, 3 * np.pi, SAMPLES),
                             np.full(SAMPLES, 5.0), np.full(SAMPLES, 10.0)])  # [θ̂, φ̂, ψ̂, Ê0, v̂0]
    controller = NetworkController(weights)
    u_controller = controller.control_bank(x_hat, np.zeros(SAMPLES))
    wrapped = np.column_stack([x_hat[:, :2], wrap_angle(x_hat[:, 2])])
    graph = onnx_bytes(weights)
    err = float(np.max(np.abs(run_onnx(graph, wrapped) - u_controller)))
    print(f"ONNX on wrap(psi) vs the controller on raw psi: max |du| = {err:.3g}")
    assert err <= TOLERANCE
    assert float(np.max(np.abs(run_onnx(graph, x_hat[:, :3]) - u_controller))) > 0.1  # the graph does not wrap
    props = {p.key: p.value for p in onnx.load_from_string(graph).metadata_props}
    assert props["psi_input"] == "wrapped into [-pi, pi)" and props["wrap_psi"] == "true"
    assert props["features"] == "theta_hat,phi_hat,psi_hat" and props["feature_set"] == "x3"


def test_the_bytes_depend_on_the_weights_only(tmp_path):
    weights = export_weights(torch_network("x3u", seed=2))
    path = tmp_path / "nn" / "weights.json"
    path.parent.mkdir()
    path.write_text(json.dumps(weights, indent=1) + "\n", encoding="utf-8")
    out = write_onnx(path, tmp_path / "nn" / "model.onnx")
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    assert out.read_bytes() == onnx_bytes(weights, sha) == onnx_bytes(json.loads(path.read_text()), sha)
    assert sorted(p.name for p in out.parent.iterdir()) == ["model.onnx", "weights.json"]  # no temporary left
    model = onnx.load(out)
    assert (model.ir_version, [(o.domain, o.version) for o in model.opset_import]) == (IR_VERSION, [("", OPSET)])
    assert model.producer_version == "" and {p.key: p.value for p in model.metadata_props}["weights_sha256"] == sha
    assert {n.op_type for n in model.graph.node} <= set(OPERATORS)


def test_a_missing_weights_file_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"nn_x/weights.json: cannot read network weights .*snakemake"):
        write_onnx(tmp_path / "nn_x" / "weights.json", tmp_path / "nn_x" / "model.onnx")
    assert not (tmp_path / "nn_x" / "model.onnx").exists()


@pytest.mark.parametrize("features", ["x3", "x3u"])
def test_casadi_through_do_mpcs_onnx_conversion_gives_the_torch_networks_u(features):
    """do-mpc's ``ONNXConversion`` (the route an NMPC takes to a network in CasADi) reads the graph as it is."""
    do_mpc = pytest.importorskip("do_mpc")
    import casadi as ca

    model = torch_network(features, seed=8)
    graph = network_graph(export_weights(model))
    converter = do_mpc.sysid.ONNXConversion(graph)
    x_sym = ca.SX.sym("x", 1, model.n_in)
    converter.convert(**{INPUT_NAME: x_sym})
    network = ca.Function("network", [x_sym], [converter[OUTPUT_NAME]])
    x = network_inputs(model.n_in, seed=9)
    u = np.asarray(network.map(len(x))(x.reshape(1, -1))).ravel()  # map: the inputs side by side, (1, n_in) each
    reference = model.predict(x)
    err = float(np.max(np.abs(u - reference)))
    print(f"CasADi (do-mpc ONNXConversion) vs torch, {features}: max |du| = {err:.3g} over {len(x)} inputs")
    assert err <= TOLERANCE


def test_onnx_inputs_are_the_modules_its_script_imports(workflow_copy, run_snakemake, monkeypatch):
    """Every towkite module the onnx script imports, directly or through another, is an input of every onnx job:
    an edit of the builder (or of the network's contract) rewrites every model.onnx."""
    from test_rules import _loaded_modules, _planned_jobs  # the codegen rule's check, for this rule
    from towkite.scripting import imported_sources

    root = workflow_copy()
    monkeypatch.chdir(root)
    script = Path("workflow") / "scripts" / "onnx_export.py"
    modules = set(imported_sources(script, "src"))
    assert {"src/towkite/policy/onnx_graph.py", "src/towkite/policy/network.py"} <= modules
    loaded = _loaded_modules(root, root / script)
    assert loaded <= modules, f"loaded but not found by imported_sources: {sorted(loaded - modules)}"
    proc = run_snakemake(root, "-n", "--cores", "1", "--configfile", "config/smoke.yaml")
    jobs = [(wildcards, inputs) for rule, wildcards, inputs in _planned_jobs(proc.stdout) if rule == "onnx"]
    assert {w["model"] for w, _ in jobs} == set(yaml.safe_load((root / "config" / "smoke.yaml").read_text())["models"])
    for wildcards, inputs in jobs:
        assert modules <= inputs, f"onnx ({wildcards['model']}) misses {sorted(modules - inputs)}"


@pytest.mark.slow
def test_every_trained_network_has_its_onnx(smoke_run):
    """The smoke pipeline writes model.onnx beside every weights.json: the bytes a rebuild gives, and torch's u."""
    config = yaml.safe_load((smoke_run / "config" / "smoke.yaml").read_text())
    for name in config["models"]:
        folder = smoke_run / "results" / "models" / name
        weights_path = folder / "weights.json"
        weights = json.loads(weights_path.read_text())
        data = (folder / "model.onnx").read_bytes()
        assert data == onnx_bytes(weights, hashlib.sha256(weights_path.read_bytes()).hexdigest()), name
        model = load_model(folder / "model.pt")
        x = network_inputs(model.n_in, seed=10)
        err = float(np.max(np.abs(run_onnx(data, x) - model.predict(x))))
        print(f"{name} ({weights['features']}): model.onnx vs model.pt, max |du| = {err:.3g}")
        assert err <= TOLERANCE, name

"""The network as an ONNX graph: ``weights.json`` → ``model.onnx``, its scalings and its clipping inside.

The graph maps a batch of network inputs ``x`` (shape (N, n_in), float64: [θ̂, φ̂ [rad], ψ̂ [rad] (, u_prev [-])],
the feature set of ``weights.json``) to the input ``u`` (shape (N, 1), float64, [-], clipped to ±u_max): the
controller's output, :meth:`towkite.policy.controller.NetworkController.control`. With ``wrap_psi`` (every network
the pipeline trains) the graph expects ψ̂ already wrapped into [-π, π) (:func:`towkite.model.wrap_angle`, as the
controller and the NMPC wrap it): the wrap needs ``Mod`` or ``Floor``, which do-mpc's ONNX conversion does not know,
and inside an NMPC ψ lies in its bounds [-π, π] anyway. The model's metadata (``psi_input``) says which.

Nodes, every one an operator of do-mpc 5.1.2's ``ONNXConversion`` (:data:`OPERATORS`), so the graph loads into
CasADi with it::

    z = (x - input_mean) * (1 / input_std)                       Sub, Mul
    z = tanh(z W_i^T + b_i)   for each hidden layer              Gemm (transB), Tanh
    v = (z W^T + b) * output_std + output_mean                   Gemm, Mul, Add
    u = v - relu(v - u_max) + relu(-v - u_max)                   Relu, Sub, Mul, Add: clip(v, -u_max, u_max)

The clip is written with ``Relu`` because do-mpc has no ``Clip``, ``Min`` or ``Max``: within ±u_max it is v
exactly; beyond, ±u_max to a rounding of v (about 1e-15). The division by input_std is a product with its
reciprocal for the same reason (a relative difference of about 1e-16).

Why the graph is written here, with the ``onnx`` helper API, and not by ``torch.onnx.export``: in torch 2.x the
exporter needs ``onnxscript`` (not a dependency), the TorchScript exporter it replaces is deprecated, and either
writes torch's version and its own node names and operator choices (``Div``, ``Clip``) into the file. Built from
``weights.json`` (the contract the controller and the C generator read, not ``model.pt``), the graph is the
deployed network, its operators are the ones chosen above, and its bytes depend on the weights only: a fixed IR
version and opset, no producer version, no timestamp, tensors as raw little-endian float64.

Imports ``onnx`` (a dependency of the pipeline's ``onnx`` rule), not torch.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from towkite.artifacts import write_bytes_atomic
from towkite.policy.network import feature_set_name, load_weights, validate_weights

#: The ONNX IR version and the default-domain opset of the graph: fixed, so the bytes do not follow the onnx
#: package's defaults. Opset 17 needs IR version 8; onnxruntime and do-mpc read both.
IR_VERSION = 8
OPSET = 17
#: Names of the graph's input and output.
INPUT_NAME = "x"
OUTPUT_NAME = "u"
#: Every operator the graph uses; all are in do-mpc 5.1.2's ``ONNXOperations``.
OPERATORS = ("Sub", "Mul", "Gemm", "Tanh", "Add", "Relu")
#: The producer named in the file (no version: the bytes must not change with the package version).
PRODUCER = "towkite"


def _constant(name: str, value: Any) -> TensorProto:
    return numpy_helper.from_array(np.ascontiguousarray(value, dtype=np.float64), name)


def network_graph(weights: dict[str, Any], weights_sha256: str | None = None) -> onnx.ModelProto:
    """The ONNX model of a ``towkite-mlp-1`` network (the layout in the module docstring).

    Parameters
    ----------
    weights : dict
        A decoded weights.json (validated here).
    weights_sha256 : str, optional
        SHA-256 of the weights.json file, stored in the metadata (``weights_sha256``) to name the network.

    Returns
    -------
    onnx.ModelProto
        Checked by ``onnx.checker``; input ``x`` (N, n_in) and output ``u`` (N, 1), float64.
    """
    weights = validate_weights(weights, "<weights of network_graph>")
    features = list(weights["features"])
    n_in = len(features)
    std = np.asarray(weights["input_std"], dtype=np.float64)
    inits = [
        _constant("input_mean", np.asarray(weights["input_mean"], dtype=np.float64)[None, :]),
        _constant("input_inv_std", (1.0 / std)[None, :]),
        _constant("output_std", [[float(weights["output_std"])]]),
        _constant("output_mean", [[float(weights["output_mean"])]]),
        _constant("u_max", [[float(weights["u_max"])]]),
        _constant("minus_one", [[-1.0]]),
    ]
    nodes = [
        helper.make_node("Sub", [INPUT_NAME, "input_mean"], ["x_centred"], name="input_centre"),
        helper.make_node("Mul", ["x_centred", "input_inv_std"], ["z0"], name="input_scale"),
    ]
    layers = weights["layers"]
    z = "z0"
    for i, layer in enumerate(layers):
        last = i == len(layers) - 1
        inits += [_constant(f"W{i}", layer["W"]), _constant(f"b{i}", layer["b"])]
        pre = "o" if last else f"a{i + 1}"
        nodes.append(helper.make_node("Gemm", [z, f"W{i}", f"b{i}"], [pre], name=f"layer{i}", transB=1))
        if not last:
            z = f"z{i + 1}"
            nodes.append(helper.make_node("Tanh", [pre], [z], name=f"tanh{i}"))
    nodes += [
        helper.make_node("Mul", ["o", "output_std"], ["o_scaled"], name="output_scale"),
        helper.make_node("Add", ["o_scaled", "output_mean"], ["u_unclipped"], name="output_shift"),
        # clip(v, -u_max, u_max) = v - relu(v - u_max) + relu(-v - u_max)
        helper.make_node("Sub", ["u_unclipped", "u_max"], ["over"], name="clip_over"),
        helper.make_node("Relu", ["over"], ["over_pos"], name="clip_over_relu"),
        helper.make_node("Mul", ["u_unclipped", "minus_one"], ["u_negated"], name="clip_negate"),
        helper.make_node("Sub", ["u_negated", "u_max"], ["under"], name="clip_under"),
        helper.make_node("Relu", ["under"], ["under_pos"], name="clip_under_relu"),
        helper.make_node("Sub", ["u_unclipped", "over_pos"], ["u_upper"], name="clip_upper"),
        helper.make_node("Add", ["u_upper", "under_pos"], [OUTPUT_NAME], name="clip_lower"),
    ]
    wrap = bool(weights["wrap_psi"])
    psi = "psi_hat wrapped into [-pi, pi) (towkite.model.wrap_angle)" if wrap else "psi_hat as estimated"
    units = ["rad", "rad", "rad", "-"][:n_in]
    graph = helper.make_graph(
        nodes, "towkite_network",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.DOUBLE, ["N", n_in],
                                       doc_string=", ".join(f"{f} [{u}]" for f, u in zip(features, units))
                                       + f"; {psi}")],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.DOUBLE, ["N", 1],
                                       doc_string="u [-], clipped to +-u_max")],
        initializer=inits,
        doc_string="towkite-mlp-1 network: estimate -> input u, the scalings and the clip inside",
    )
    model = helper.make_model(graph, producer_name=PRODUCER, ir_version=IR_VERSION,
                              opset_imports=[helper.make_opsetid("", OPSET)])
    metadata = {"format": weights["format"], "feature_set": feature_set_name(features),
                "features": ",".join(features), "wrap_psi": str(wrap).lower(),
                "psi_input": "wrapped into [-pi, pi)" if wrap else "unwrapped",
                "u_max": repr(float(weights["u_max"]))}
    if weights_sha256 is not None:
        metadata["weights_sha256"] = weights_sha256
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)
    return model


def onnx_bytes(weights: dict[str, Any], weights_sha256: str | None = None) -> bytes:
    """The serialised :func:`network_graph` (deterministic: the same weights give the same bytes)."""
    return network_graph(weights, weights_sha256).SerializeToString(deterministic=True)


def write_onnx(weights_path: str | Path, out: str | Path) -> Path:
    """``weights.json`` → ``model.onnx``, written to a temporary name beside ``out`` and renamed.

    Parameters
    ----------
    weights_path : path
        The network's weights.json (read with :func:`towkite.policy.network.load_weights`, which names a bad file).
    out : path
        The model.onnx to write.

    Returns
    -------
    pathlib.Path
        ``out``.
    """
    weights_path, out = Path(weights_path), Path(out)
    sha = hashlib.sha256(weights_path.read_bytes()).hexdigest() if weights_path.is_file() else None
    write_bytes_atomic(onnx_bytes(load_weights(weights_path), sha), out)
    return out

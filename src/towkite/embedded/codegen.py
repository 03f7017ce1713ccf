"""C code generation for the firmware: every generated source of one network, into a directory of its own.

Everything the chip runs that depends on the model or on trained numbers is generated, never written into
``firmware/``: the EKF from the one CasADi model (:mod:`towkite.embedded.ekf_codegen`) and the network from
``weights.json`` (:mod:`towkite.embedded.network_codegen`, with the Q15 quantisation of
:mod:`towkite.embedded.quantize`). The workflow's ``codegen`` rule lists every module its script imports, these
and the model among them, as inputs, so an edit of any of them regenerates the C.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from towkite.embedded.ekf_codegen import generate_ekf
from towkite.embedded.network_codegen import (
    write_network_config,
    write_network_header,
    write_network_q_header,
    write_tanh_header,
)
from towkite.model import KiteModel
from towkite.policy.network import load_weights


def generate(weights_path: Path | str, out_dir: Path | str, model: KiteModel, t_e: float,
             Q: Sequence[float], R: Sequence[float], P0: Sequence[float]) -> list[Path]:
    """Generate every firmware header and source of one network into ``out_dir``.

    Parameters
    ----------
    weights_path : path
        The network's ``weights.json`` (:mod:`towkite.policy.network`).
    out_dir : path
        Directory of the generated sources (created).
    model : KiteModel
        The one kite model.
    t_e : float
        EKF step [s].
    Q, R, P0 : sequence of float
        Diagonals of the EKF's process-noise (5), measurement-noise (2, [rad²]) and initial (5) covariances.

    Returns
    -------
    list of pathlib.Path
        ``ekf_model.c``, ``ekf_model.h``, ``ekf_params.h``, ``nn_config.h``, ``nn_weights.h``,
        ``nn_tanh_table.h`` and ``nn_weights_q.h``.
    """
    weights = load_weights(weights_path)
    out_dir = Path(out_dir)
    files = generate_ekf(out_dir, model, t_e, Q, R, P0)
    files.append(write_network_config(weights, out_dir / "nn_config.h"))
    files.append(write_network_header(weights, out_dir / "nn_weights.h"))
    files.append(write_tanh_header(out_dir / "nn_tanh_table.h"))
    files.append(write_network_q_header(weights, out_dir / "nn_weights_q.h"))
    return files

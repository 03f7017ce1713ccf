"""The tree_ip solver's iterates on a fixed set of solves, each set as one SHA-256: what a rewrite of the library
that claims to change no number must leave alone, to the bit (tests/test_tree_ip.py compares them with the digests
recorded before the library became a header, an algorithm unit and a generated unit).

The sets, at the paper's settings and horizon 20 (tests/test_tree_ip.py's ``settings``): ``make bench``'s nominal
closed loop of eight warm-started steps (its iterations, statuses, states, guesses, inputs, costs and last plan), and
its warm guesses solved in turn by a fresh solver with ``warm_start`` ``primal`` and ``primal_dual`` (each solution,
every statistic, and the stored multipliers at the end). Only the solver's public interface is used, so the same
function records the digests of any version of it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from towkite.model import KiteModel
from towkite.nmpc.settings import NMPCSettings
from towkite.nmpc.tree_ip import TreeIPSolver

CONFIG = Path(__file__).resolve().parents[1] / "config" / "config.yaml"


def _update(h: "hashlib._Hash", *values) -> None:
    for v in values:
        h.update(np.ascontiguousarray(v, dtype=float).tobytes() if not isinstance(v, (str, dict, list)) else
                 json.dumps(v, sort_keys=True).encode())


def iterates_digests(model: KiteModel, settings: NMPCSettings) -> dict[str, str]:
    """SHA-256 of each set of solves (``closed_loop``, ``primal``, ``primal_dual``)."""
    from towkite.tools.bench_nmpc import run_fast

    config = yaml.safe_load(CONFIG.read_text())
    rec = run_fast(model, settings, config, 8)
    loop = hashlib.sha256()
    _update(loop, rec["iterations"], rec["status"], rec["controller"].last_solution)
    for x, u_prev, guess, u0, f in rec["cases"]:
        _update(loop, x, u_prev, guess, u0, f)
    digests = {"closed_loop": loop.hexdigest()}
    problem = rec["controller"].problem
    for warm_start in ("primal", "primal_dual"):
        options = replace(settings.solver.tree_ip, warm_start=warm_start)
        tree, h = TreeIPSolver(problem, settings.problem, options, model), hashlib.sha256()
        for x, u_prev, guess, _, _ in rec["cases"]:
            tree.warm_duals_next = True
            w = tree(x0=guess, p=np.r_[x, u_prev, 0.0], lbx=problem.lbw, ubx=problem.ubw, lbg=problem.lbg,
                     ubg=problem.ubg)["x"]
            _update(h, w, tree.stats())
        state = tree.warm_state()
        _update(h, "none" if state is None else state)
        digests[warm_start] = h.hexdigest()
    return digests


def paper_settings(horizon: int = 20) -> NMPCSettings:
    """The paper's NMPC settings at ``horizon``, solved by tree_ip."""
    return NMPCSettings.from_config(yaml.safe_load(CONFIG.read_text()), horizon=horizon).with_solver("tree_ip")


if __name__ == "__main__":  # record: python tests/tree_ip_iterates.py
    print(json.dumps(iterates_digests(KiteModel(), paper_settings()), indent=2))

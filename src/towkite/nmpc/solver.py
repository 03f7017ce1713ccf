"""The one solver factory of the NMPC: the NLP solver that ``nmpc_solver.name`` names, for the stacked problem.

* ``tree_ip``: the C tree interior-point solver of :mod:`towkite.nmpc.tree_ip` (needs a C compiler).
* ``fatrop``: on its compiled NLP library (:mod:`towkite.nmpc.fatrop`, ``nmpc_solver.fatrop.layout`` stacked or
  series), or on CasADi's SX expansion of the NLP with ``nmpc_solver.fatrop.compiled: false`` or without a C compiler
  (with a warning).
* ``ipopt``: the plain baseline, the NLP expanded to SX, CasADi's AD, IPOPT's default options but ``tol`` and
  ``max_iter`` (``nmpc_solver.ipopt``).

Every solver is called like an ``nlpsol`` on the stacked problem (``solver(x0=, p=, lbx=, ubx=, lbg=, ubg=)``
returning ``x`` and ``f``, and ``solver.stats()``).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Protocol

import casadi as ca

from towkite import compiled
from towkite.compiled import CompiledLibrary
from towkite.model import KiteModel
from towkite.nmpc import fatrop, tree_ip
from towkite.nmpc.problem import MultiStageNLP
from towkite.nmpc.settings import IpoptOptions, NMPCSettings


class NLPSolver(Protocol):
    """What the controller calls: an ``nlpsol`` or a solver called like one."""

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg) -> dict: ...

    def stats(self) -> dict: ...


def ipopt_solver(problem: MultiStageNLP, options: IpoptOptions, name: str) -> ca.Function:
    """Plain IPOPT on ``problem``'s NLP expanded to SX (``options.tol``, ``options.max_iter``)."""
    opts = {"expand": True, "print_time": False,
            "ipopt": {"print_level": 0, "sb": "yes", "tol": options.tol, "max_iter": options.max_iter}}
    return ca.nlpsol(name, "ipopt", problem.nlp, opts)


def create_solver(problem: MultiStageNLP, settings: NMPCSettings, model: KiteModel,
                  name: str = "rnmpc") -> tuple[NLPSolver, CompiledLibrary | None]:
    """The solver ``settings.solver.name`` for ``problem`` and the compiled library it runs on (None: none).

    ``name`` labels CasADi's ``nlpsol``.

    Raises
    ------
    RuntimeError
        For ``tree_ip`` when no C compiler is installed.
    """
    options = settings.solver
    if options.name == "tree_ip":
        if compiled.compiler() is None:
            raise RuntimeError("nmpc_solver.name: tree_ip needs a C compiler (gcc, cc or $CC) to build its library; "
                               "install gcc or set nmpc_solver.name: ipopt")
        solver = tree_ip.TreeIPSolver(problem, settings.problem, options.tree_ip, model)
        return solver, solver.library
    if options.name == "fatrop":
        if not options.fatrop.compiled:
            return fatrop.expanded_solver(problem, options.fatrop, name), None
        if compiled.compiler() is None:
            warnings.warn("no C compiler found: fatrop falls back to CasADi's SX expansion of the NLP (much slower); "
                          "install gcc for the compiled NLP library", RuntimeWarning, stacklevel=3)
            return fatrop.expanded_solver(problem, options.fatrop, name), None
        lib = fatrop.compiled_library(model, settings.problem, options.fatrop.layout)
        if options.fatrop.layout == "series":
            return fatrop.SeriesSolver(problem, options.fatrop, lib, name), lib
        return fatrop.stacked_solver(problem, options.fatrop, lib, name), lib
    return ipopt_solver(problem, options.ipopt, name), None


def solver_library(model: KiteModel, settings: NMPCSettings, root: Path | None = None) -> CompiledLibrary:
    """Generate and compile (or load from the cache under ``root``) the library ``settings.solver.name`` runs on.

    Raises
    ------
    ValueError
        For ``ipopt``, which runs on no library.
    """
    name = settings.solver.name
    if name == "tree_ip":
        return tree_ip.compiled_library(model, settings.problem, root)
    if name == "fatrop":
        return fatrop.compiled_library(model, settings.problem, settings.solver.fatrop.layout, root)
    raise ValueError(f"nmpc_solver.name: {name} runs on no compiled library (tree_ip and fatrop do)")

"""The one solver factory of the NMPC: the NLP solver that ``nmpc.solver`` names, for the stacked problem.

* ``tree_ip``: the C tree interior-point solver of :mod:`towkite.nmpc.tree_ip` (needs a C compiler).
* ``fatrop``: on its compiled NLP library (:mod:`towkite.nmpc.fatrop`, ``nmpc.layout`` stacked or series), or on
  CasADi's SX expansion of the NLP with ``nmpc.compiled: false`` or without a C compiler (with a warning).
* ``ipopt``: the plain baseline, the NLP expanded to SX, CasADi's AD, IPOPT's default options but ``tol`` and
  ``max_iter``.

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
from towkite.nmpc.problem import MultiStageNLP, NMPCSettings


class NLPSolver(Protocol):
    """What the controller calls: an ``nlpsol`` or a solver called like one."""

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg) -> dict: ...

    def stats(self) -> dict: ...


def ipopt_solver(problem: MultiStageNLP, settings: NMPCSettings, name: str) -> ca.Function:
    """Plain IPOPT on ``problem``'s NLP expanded to SX (``settings.tol``, ``settings.max_iter``)."""
    opts = {"expand": True, "print_time": False,
            "ipopt": {"print_level": 0, "sb": "yes", "tol": settings.tol, "max_iter": settings.max_iter}}
    return ca.nlpsol(name, "ipopt", problem.nlp, opts)


def create_solver(problem: MultiStageNLP, settings: NMPCSettings, model: KiteModel,
                  name: str = "rnmpc") -> tuple[NLPSolver, CompiledLibrary | None]:
    """The solver of ``settings.solver`` for ``problem`` and the compiled library it runs on (None: none).

    ``name`` labels CasADi's ``nlpsol``.

    Raises
    ------
    RuntimeError
        For ``tree_ip`` when no C compiler is installed.
    """
    if settings.solver == "tree_ip":
        if compiled.compiler() is None:
            raise RuntimeError("nmpc.solver: tree_ip needs a C compiler (gcc, cc or $CC) to build its library; "
                               "install gcc or set nmpc.solver: ipopt")
        solver = tree_ip.TreeIPSolver(problem, settings, model)
        return solver, solver.library
    if settings.solver == "fatrop":
        if not settings.compiled:
            return fatrop.expanded_solver(problem, settings, name), None
        if compiled.compiler() is None:
            warnings.warn("no C compiler found: fatrop falls back to CasADi's SX expansion of the NLP (much slower); "
                          "install gcc for the compiled NLP library", RuntimeWarning, stacklevel=3)
            return fatrop.expanded_solver(problem, settings, name), None
        lib = fatrop.compiled_library(model, settings)
        if settings.layout == "series":
            return fatrop.SeriesSolver(problem, settings, lib, name), lib
        return fatrop.stacked_solver(problem, settings, lib, name), lib
    return ipopt_solver(problem, settings, name), None


def solver_library(model: KiteModel, settings: NMPCSettings, root: Path | None = None) -> CompiledLibrary:
    """Generate and compile (or load from the cache under ``root``) the library ``settings.solver`` runs on.

    Raises
    ------
    ValueError
        For ``ipopt``, which runs on no library.
    """
    if settings.solver == "tree_ip":
        return tree_ip.compiled_library(model, settings, root)
    if settings.solver == "fatrop":
        return fatrop.compiled_library(model, settings, root)
    raise ValueError(f"nmpc.solver: {settings.solver} runs on no compiled library (tree_ip and fatrop do)")

"""How the NMPC's problem is solved: each NLP solver's options, apart from the problem (config section ``nmpc_solver``).

The problem (horizon, sampling time, weights, scenarios) is :class:`towkite.nmpc.problem.NMPCProblem`, from the
config section ``nmpc``; the solver that flies and every solver's own options are :class:`SolverOptions`, from
``nmpc_solver``; :class:`NMPCSettings` is the pair a controller is built from (acados' ``AcadosOcp`` with its
``AcadosOcpOptions``). Each solver has its own options object, so a reference solver (:meth:`NMPCSettings.with_solver`)
runs on the same problem with its own tolerance, and no option means one thing to one solver and another to the next.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from towkite.configuration import require_section_keys
from towkite.nmpc.problem import NMPCProblem

__all__ = ["SOLVERS", "LAYOUTS", "WARM_STARTS", "FATROP_OWN_KEYS", "TOL_MAX", "TreeIPOptions", "FatropOptions",
           "IpoptOptions", "SolverOptions", "NMPCSettings"]

#: NLP solvers of the controller (``nmpc_solver.name``).
SOLVERS = ("tree_ip", "fatrop", "ipopt")
#: How fatrop sees the four scenarios (``nmpc_solver.fatrop.layout``).
LAYOUTS = ("stacked", "series")
#: What a warm-started tree_ip solve starts from (``nmpc_solver.tree_ip.warm_start``).
WARM_STARTS = ("primal", "primal_dual")
#: fatrop options that have a key of their own in ``nmpc_solver.fatrop`` (refused in its ``extra``).
FATROP_OWN_KEYS = ("tol", "max_iter", "mu_init", "bound_push")
#: Largest convergence tolerance of every solver: they lie in (0, TOL_MAX]; the schema's bound.
TOL_MAX = 0.1


def _check_iterations_and_tol(section: str, max_iter: int, tol: float) -> None:
    if max_iter < 1:
        raise ValueError(f"{section}.max_iter must be >= 1, got {max_iter!r}")
    if not (np.isfinite(tol) and 0 < tol <= TOL_MAX):
        raise ValueError(f"{section}.tol = {tol!r} must lie in (0, {TOL_MAX}]; set a tolerance such as 1e-6")


def _check_open_unit(section: str, **values: float) -> None:
    for key, value in values.items():
        if not (np.isfinite(value) and 0 < value < 1):
            raise ValueError(f"{section}.{key} = {value!r} must lie in (0, 1)")


@dataclass(frozen=True)
class TreeIPOptions:
    """Options of tree_ip, the scenario-tree interior point (``nmpc_solver.tree_ip``, :mod:`towkite.nmpc.tree_ip`).

    Attributes
    ----------
    tol : float
        Convergence tolerance of the scaled KKT error, in (0, :data:`TOL_MAX`].
    max_iter : int
        Iteration limit per solve, ≥ 1; it also sizes the line-search filter.
    mu_init : float
        Initial barrier parameter, in (0, 1).
    bound_push : float
        IPOPT's ``bound_push`` (and ``bound_frac``), in (0, 1): how far inside the bounds the initial point and
        slacks are put, relative to max(1, |bound|).
    warm_start : str
        One of :data:`WARM_STARTS`. Both take the previous solution shifted by one stage as the primal guess;
        ``"primal"`` with tree_ip's own initial multipliers, ``"primal_dual"`` with the multipliers at which the
        previous solve left its first barrier problem, shifted by one stage. A cold start or retry uses its own.
    """

    tol: float
    max_iter: int
    mu_init: float
    bound_push: float
    warm_start: str

    def __post_init__(self) -> None:
        _check_iterations_and_tol("nmpc_solver.tree_ip", self.max_iter, self.tol)
        _check_open_unit("nmpc_solver.tree_ip", mu_init=self.mu_init, bound_push=self.bound_push)
        if self.warm_start not in WARM_STARTS:
            raise ValueError(f"nmpc_solver.tree_ip.warm_start must be one of {', '.join(WARM_STARTS)}, "
                             f"got {self.warm_start!r}")


@dataclass(frozen=True)
class FatropOptions:
    """Options of fatrop, the general structure-exploiting OCP solver (``nmpc_solver.fatrop``,
    :mod:`towkite.nmpc.fatrop`).

    Attributes
    ----------
    tol, max_iter, mu_init, bound_push
        As :class:`TreeIPOptions`' (fatrop's options of the same names).
    compiled : bool
        Evaluate the NLP and its exact derivatives from a compiled library of per-stage blocks (cached per
        formulation). False: CasADi's SX expansion (no compiler needed).
    layout : str
        One of :data:`LAYOUTS`: how the four scenarios form one OCP. ``"stacked"``: side by side, N + 1 stages of
        16 states and 8 inputs. ``"series"``: one after another, 4 (N + 1) stages of 5 states ``[x, u_prev, carry]``
        and 2 inputs ``[u, σ]`` (:class:`towkite.nmpc.fatrop.SeriesLayout`), with cheaper Riccati steps. Needs the
        compiled library (without a compiler the stacked SX expansion is used).
    extra : tuple of (str, value) pairs
        Further fatrop options passed verbatim (config: an optional mapping ``extra``, e.g.
        ``{mu_linear_decrease_factor: 0.1}``; absent: none); the :data:`FATROP_OWN_KEYS` are refused.
        ``python -m towkite.tools.nmpc_tuning`` measures such variants on replayed problems.
    """

    tol: float
    max_iter: int
    mu_init: float
    bound_push: float
    compiled: bool
    layout: str
    extra: tuple[tuple[str, float | int | bool], ...] = ()

    def __post_init__(self) -> None:
        _check_iterations_and_tol("nmpc_solver.fatrop", self.max_iter, self.tol)
        _check_open_unit("nmpc_solver.fatrop", mu_init=self.mu_init, bound_push=self.bound_push)
        if self.layout not in LAYOUTS:
            raise ValueError(f"nmpc_solver.fatrop.layout must be 'stacked' or 'series', got {self.layout!r}")
        for key, value in self.extra:
            if key in FATROP_OWN_KEYS:
                raise ValueError(f"nmpc_solver.fatrop.extra.{key}: set it with nmpc_solver.fatrop.{key} instead")
            if isinstance(value, str) or not np.isfinite(float(value)):
                raise ValueError(f"nmpc_solver.fatrop.extra.{key} must be a finite number or a boolean, got {value!r}")

    def solver_options(self) -> dict[str, Any]:
        """fatrop's own options dict (``print_level`` 0)."""
        return {"print_level": 0, "tol": self.tol, "max_iter": self.max_iter, "mu_init": self.mu_init,
                "bound_push": self.bound_push, **dict(self.extra)}


@dataclass(frozen=True)
class IpoptOptions:
    """Options of plain IPOPT, the baseline (``nmpc_solver.ipopt``): IPOPT's defaults but these two.

    Attributes
    ----------
    tol : float
        IPOPT's ``tol``, in (0, :data:`TOL_MAX`].
    max_iter : int
        IPOPT's ``max_iter``, ≥ 1.
    """

    tol: float
    max_iter: int

    def __post_init__(self) -> None:
        _check_iterations_and_tol("nmpc_solver.ipopt", self.max_iter, self.tol)


_OPTION_CLASSES = {"tree_ip": TreeIPOptions, "fatrop": FatropOptions, "ipopt": IpoptOptions}


@dataclass(frozen=True)
class SolverOptions:
    """The NLP solver that flies and the options of each (config section ``nmpc_solver``).

    Attributes
    ----------
    name : str
        One of :data:`SOLVERS`: ``"tree_ip"`` (:mod:`towkite.nmpc.tree_ip`), ``"fatrop"``
        (:mod:`towkite.nmpc.fatrop`) or ``"ipopt"`` (plain baseline).
    tree_ip : TreeIPOptions or None
    fatrop : FatropOptions or None
    ipopt : IpoptOptions or None
        Each solver's options; those of the others than ``name`` serve the reference solves
        (:meth:`NMPCSettings.with_solver`). The config has all three (the schema requires them); a campaign's
        shard is handed the flying solver's only (:mod:`towkite.sim.dependencies`), so the others may be None.
    """

    name: str
    tree_ip: TreeIPOptions | None
    fatrop: FatropOptions | None
    ipopt: IpoptOptions | None

    def __post_init__(self) -> None:
        if self.name not in SOLVERS:
            raise ValueError(f"nmpc_solver.name must be one of {', '.join(SOLVERS)}, got {self.name!r}")
        if getattr(self, self.name) is None:
            raise ValueError(f"nmpc_solver.name is {self.name} but nmpc_solver.{self.name} is not given; add the "
                             f"section nmpc_solver.{self.name} (config/config.yaml has every solver's)")

    @property
    def active(self) -> TreeIPOptions | FatropOptions | IpoptOptions:
        """The options of the solver ``name``."""
        return getattr(self, self.name)

    @property
    def max_iter(self) -> int:
        """The iteration limit of the solver ``name``."""
        return self.active.max_iter

    @property
    def warm_duals(self) -> bool:
        """Whether warm solves start from stored multipliers (tree_ip with ``warm_start: primal_dual``)."""
        return self.name == "tree_ip" and self.tree_ip.warm_start == "primal_dual"

    @classmethod
    def from_config(cls, section: Mapping[str, Any], *, require_all: bool = True) -> "SolverOptions":
        """Options from the config section ``nmpc_solver``.

        Every solver's section is required, or with ``require_all`` False only ``name``'s (a campaign's shard is
        handed the flying solver's options alone, :mod:`towkite.sim.dependencies`; the others are then None).
        Within a section every key but ``fatrop.extra`` is required. Unknown keys are rejected, each error naming
        its key.
        """
        section = dict(section)
        require_section_keys("nmpc_solver", section, [f.name for f in fields(cls)],
                      optional=() if require_all else tuple(_OPTION_CLASSES))
        built = {}
        for name, options_class in _OPTION_CLASSES.items():
            if section.get(name) is None:
                built[name] = None
                continue
            sub = dict(section[name])
            optional = ("extra",) if name == "fatrop" else ()
            require_section_keys(f"nmpc_solver.{name}", sub, [f.name for f in fields(options_class)], optional)
            if name == "fatrop":
                sub["extra"] = tuple(sorted(dict(sub.get("extra") or {}).items()))
            built[name] = options_class(**sub)
        return cls(name=section["name"], **built)


@dataclass(frozen=True)
class NMPCSettings:
    """What a multi-stage NMPC is built from: its problem and how it is solved.

    Attributes
    ----------
    problem : NMPCProblem
        The problem (config section ``nmpc``).
    solver : SolverOptions
        The solver that flies and each solver's options (config section ``nmpc_solver``).
    """

    problem: NMPCProblem
    solver: SolverOptions

    def with_solver(self, name: str) -> "NMPCSettings":
        """The same problem solved by solver ``name`` with its own options (a reference beside the configured one).

        Raises
        ------
        ValueError
            If these settings lack ``name``'s options (a shard's settings have the flying solver's only).
        """
        if name in SOLVERS and getattr(self.solver, name) is None:
            raise ValueError(f"these NMPC settings have no nmpc_solver.{name} section (a campaign's shard is given "
                             f"the options of its flying solver, {self.solver.name}, only); build them from the whole "
                             "config to run a reference solver")
        return replace(self, solver=replace(self.solver, name=name))

    def with_problem(self, **changes: Any) -> "NMPCSettings":
        """These settings with the problem's fields ``changes`` replaced (e.g. a campaign's own ``t_c``)."""
        return replace(self, problem=replace(self.problem, **changes))

    @classmethod
    def from_config(cls, config: Mapping[str, Any], *, require_all: bool = True,
                    **problem_changes: Any) -> "NMPCSettings":
        """Settings from the config sections ``nmpc`` and ``nmpc_solver`` (``require_all``: as
        :meth:`SolverOptions.from_config`), the problem's fields ``problem_changes`` replaced (e.g. ``t_c=`` a
        campaign's)."""
        problem = NMPCProblem.from_config({**config["nmpc"], **problem_changes})
        return cls(problem=problem, solver=SolverOptions.from_config(config["nmpc_solver"], require_all=require_all))

"""The robust multi-stage NMPC: the problem and its solvers.

Modules, each importing only those before it: :mod:`~towkite.nmpc.problem` (sizes, settings, the stacked NLP),
:mod:`~towkite.nmpc.build` (the cache of compiled C libraries), :mod:`~towkite.nmpc.fatrop` and
:mod:`~towkite.nmpc.tree_ip` (the two structure-exploiting solvers), :mod:`~towkite.nmpc.solver` (the one solver
factory) and :mod:`~towkite.nmpc.controller` (the controller).
"""

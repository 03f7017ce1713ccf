"""The robust multi-stage NMPC: the problem and its solvers.

Modules, each importing only those before it: :mod:`~towkite.nmpc.problem` (sizes, the problem, the stacked NLP),
:mod:`~towkite.nmpc.settings` (each solver's options, apart from the problem),
:mod:`~towkite.nmpc.lanes` (C that evaluates a stage on the four chains at once), :mod:`~towkite.nmpc.fatrop` and
:mod:`~towkite.nmpc.tree_ip` (the two structure-exploiting solvers), :mod:`~towkite.nmpc.solver` (the one solver
factory) and :mod:`~towkite.nmpc.controller` (the controller). The compiled C libraries live in the cache of
:mod:`towkite.compiled`.
"""

"""Towing-kite robust NMPC, its deep-learning approximation, statistical backoff verification and firmware.

Reproduction of Lucia et al., "Learning-based approximation of robust nonlinear predictive control with
state estimation applied to a towing kite". See ``config/README.md#decisions`` for every decision the paper leaves open.

The Python API (:mod:`towkite.api`) is available here: :func:`load_controller`, :func:`fly`,
:func:`read_certificate`, :func:`read_certificates`, :class:`Controller`, :class:`Certificate`. It is imported on
first use, so ``import towkite`` stays light (no numpy, CasADi or torch).
"""

import importlib

__version__ = "0.1.0"

#: The names :mod:`towkite.api` provides here, imported on first access.
_API = ("Certificate", "Controller", "fly", "load_controller", "read_certificate", "read_certificates")
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> object:
    if name in _API:
        # by name, not by an import statement: the rules track the modules their scripts import by following import
        # statements (towkite.scripting.imported_sources), and every script runs this file, none uses the API
        return getattr(importlib.import_module("towkite.api"), name)
    raise AttributeError(f"module 'towkite' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])

"""Snakemake rule scripts: their one set-up (logging and any traceback go to the rule's log file), and the
package modules a script imports (read with :mod:`ast`), for a rule that lists them as its inputs."""

from __future__ import annotations

import ast
import logging
import os
import sys
from pathlib import Path
from types import TracebackType
from typing import Any

__all__ = ["imported_sources", "rule_logger"]

_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def rule_logger(smk: Any, name: str | None = None) -> logging.Logger:
    """Send logging of the whole process, and the traceback of an uncaught exception, to the rule's log.

    Parameters
    ----------
    smk : snakemake.script.Snakemake
        The object Snakemake injects into a rule's script as ``snakemake``; its first ``log`` file is used.
    name : str, optional
        Logger name (default: the rule's name).

    Returns
    -------
    logging.Logger
        The script's logger.
    """
    logging.basicConfig(filename=smk.log[0], filemode="w", level=logging.INFO, format=_FORMAT, force=True)
    log = logging.getLogger(name or smk.rule)

    def _log_uncaught(kind: type[BaseException], exc: BaseException, tb: TracebackType | None) -> None:
        log.error("rule %s failed", smk.rule, exc_info=(kind, exc, tb))
        sys.__excepthook__(kind, exc, tb)

    sys.excepthook = _log_uncaught
    return log


def imported_sources(script: str | os.PathLike, src: str | os.PathLike, package: str = "towkite") -> list[str]:
    """The source files of the ``package`` modules a script imports, directly or through one another.

    The files are read with :mod:`ast`, not imported. Every ``import`` and ``from ... import`` statement of a
    file counts, wherever it stands (in a function too); a relative one is resolved against the module's
    package, and ``from a.b import c`` counts module ``a.b.c`` when there is one. A module's packages count
    with it (their ``__init__.py`` runs before it). Modules outside ``package`` are not followed.

    Parameters
    ----------
    script : path
        The file whose imports are followed (a rule's script, or a module).
    src : path
        The directory that holds ``package`` (``src`` in the checkout); the paths returned start with it.
    package : str
        The top-level package whose modules are followed.

    Returns
    -------
    list of str
        The file of every module reached (``<src>/<package>/.../<module>.py`` or ``.../__init__.py``),
        sorted; ``script`` itself only when a module it reaches imports it.

    Raises
    ------
    FileNotFoundError
        When a module of ``package`` that a file imports is not under ``src``.
    """
    src = Path(src)
    found: dict[str, Path] = {}
    pending = [(Path(script), None)]
    while pending:
        path, name = pending.pop()
        for module, required in _imports(path, name, path.name == "__init__.py"):
            parts = module.split(".")
            if parts[0] != package:
                continue
            for depth in range(1, len(parts) + 1):
                dotted = ".".join(parts[:depth])
                if dotted in found:
                    continue
                file = _module_file(src, parts[:depth])
                if file is None:
                    if required or depth < len(parts):  # only a from-import's name may be no module
                        raise FileNotFoundError(f"{path} imports {module}: no module {dotted} under {src}")
                    break
                found[dotted] = file
                pending.append((file, dotted))
    return sorted(str(f) for f in found.values())


def _module_file(src: Path, parts: list[str]) -> Path | None:
    """``<src>/<parts>.py`` or ``<src>/<parts>/__init__.py``, whichever exists, else None."""
    base = src.joinpath(*parts)
    for candidate in (base.parent / f"{base.name}.py", base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(path: Path, module: str | None, is_package: bool) -> list[tuple[str, bool]]:
    """(dotted name, whether it must be a module) of every name the file ``path`` of module ``module`` imports."""
    names = []
    for node in ast.walk(ast.parse(path.read_bytes(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.extend((alias.name, True) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if module is None:
                    continue  # a relative import outside any package fails when run; nothing to follow
                package = module.split(".") if is_package else module.split(".")[:-1]
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module
            names.append((base, True))
            # ``from a.b import c``: c may be a module of a.b, or a name defined in it
            names.extend((f"{base}.{alias.name}", False) for alias in node.names if alias.name != "*")
    return names

"""The one set-up of a Snakemake rule's script: logging and any traceback go to the rule's log file."""

from __future__ import annotations

import logging
import sys
from types import TracebackType
from typing import Any

__all__ = ["rule_logger"]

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

"""Measured figures against their targets (the embedded stage's, and ``make bench``'s NMPC figures): recorded and
warned about, never fatal."""

from __future__ import annotations

import logging
import math
import sys
from typing import Any, Mapping

__all__ = ["meets_targets"]

_log = logging.getLogger(__name__)


def meets_targets(measured: Mapping[str, Any], targets: Mapping[str, float], artifact: str,
                  keys: Mapping[str, str] | None = None, logger: logging.Logger | None = None,
                  at_least: frozenset[str] = frozenset()) -> dict[str, bool]:
    """``{name: measured ≤ target}`` for every target (≥ for the names in ``at_least``); a missed or unmeasured one
    is logged as a warning.

    Parameters
    ----------
    measured : mapping
        The artifact's figures.
    targets : mapping
        Target of each figure, by name: an upper bound, or a lower bound for the names in ``at_least``.
    artifact : str
        The artifact's name for the warning (e.g. the path of ``timing.json``).
    keys : mapping, optional
        Key of ``measured`` for a target name (default: the name itself).
    logger : logging.Logger, optional
        Where the warnings go (default: this module's logger).
    at_least : frozenset of str, optional
        Target names whose figure must reach the target from above (a speed-up, say).

    Returns
    -------
    dict of bool
        ``False`` for a figure on the wrong side of its target, missing or NaN. The pipeline does not fail on a miss.
    """
    log = logger or _log
    keys = keys or {}
    met = {}
    for name, target in targets.items():
        key = keys.get(name, name)
        value = measured.get(key)
        lower = name in at_least
        ok = isinstance(value, (int, float)) and not math.isnan(float(value)) and \
            (float(value) >= float(target) if lower else float(value) <= float(target))
        met[name] = bool(ok)
        if not ok:
            what = "not measured" if value is None else f"{value!r}"
            msg = f"TARGET MISSED in {artifact}: {key} = {what}, target {'>=' if lower else '<='} {target!r}"
            log.warning(msg)
            print(f"WARNING: {msg}", file=sys.stderr)
    return met

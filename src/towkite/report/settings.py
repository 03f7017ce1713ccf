"""The ``report:`` section of the config: which campaigns the report's figures and comparisons show."""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

__all__ = ["report_settings"]

def report_settings(section: Mapping[str, Any], optional_inputs: Collection[str]) -> dict[str, Any]:
    """The ``report:`` section of the config (every key required by the schema), with ``require`` checked.

    Keys: ``figure_campaigns`` (``rnmpc`` and ``nn``: the campaigns drawn in Fig. 2 and Fig. 3, one run of each),
    ``figure_run`` (the run index drawn), ``feature_comparison`` (network input ``x3``/``x3u`` → the closed-loop
    campaign flying it, or None: no input study in this run), ``noise`` (``base``, ``low``, ``high``: the campaigns
    of the noise study),
    ``speed_campaign`` (the RNMPC campaign whose ``solve_s`` column gives the in-loop solve time), ``require``
    (optional inputs, named by the workflow, the report must have), ``readme_skip_sections`` (headings of
    config/README.md left out of the decisions section), ``title``.

    Parameters
    ----------
    section : mapping
        ``config["report"]``, checked by the schema.
    optional_inputs : collection of str
        The names ``report.require`` may list (the workflow's optional inputs of the report).

    Raises
    ------
    ValueError
        A ``require`` entry that is no optional input.
    """
    out = dict(section)
    bad = [r for r in out["require"] if r not in optional_inputs]
    if bad:
        raise ValueError(f"report.require: {bad} are none of the optional inputs {sorted(optional_inputs)}")
    return out

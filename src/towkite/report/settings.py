"""The ``report:`` section of the config: which campaigns the report's figures and comparisons show."""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

__all__ = ["DEFAULTS", "report_settings"]

#: Every ``report:`` key with its default.
#:
#: * ``figure_campaigns`` — ``rnmpc`` and ``nn``: the campaigns drawn in Fig. 2 and Fig. 3 (one run of each);
#: * ``figure_run`` — the run index drawn;
#: * ``feature_comparison`` — network input (``x3``, ``x3u``) → the closed-loop campaign flying it;
#: * ``noise`` — ``base``, ``low``, ``high``: the campaigns of the noise study;
#: * ``speed_campaign`` — the RNMPC campaign whose ``solve_s`` column gives the in-loop solve time;
#: * ``require`` — optional inputs (named by the workflow) the report must have;
#: * ``readme_skip_sections`` — headings of config/README.md left out of the decisions section;
#: * ``title`` — the document's title.
DEFAULTS: dict[str, Any] = {
    "figure_campaigns": {"rnmpc": "test_rnmpc_eta", "nn": "nn_eta_tc150"},
    "figure_run": 0,
    "feature_comparison": {"x3": "nn_eta0_tc150", "x3u": "nn_eta0_x3u_tc150"},
    "noise": {"base": "nn_eta_tc150", "low": "nn_eta_tc150_noise001", "high": "nn_eta_tc150_noise030"},
    "speed_campaign": "test_rnmpc_eta0",
    "require": [],
    "readme_skip_sections": ["Keys"],
    "title": "Reproduction: learning-based approximation of robust NMPC with state estimation for a towing kite",
}


def report_settings(config: Mapping[str, Any], optional_inputs: Collection[str]) -> dict[str, Any]:
    """:data:`DEFAULTS` updated with ``config["report"]``.

    Parameters
    ----------
    config : mapping
        The whole pipeline config (``report`` may be missing: all defaults are used).
    optional_inputs : collection of str
        The names ``report.require`` may list (the workflow's optional inputs of the report).

    Raises
    ------
    ValueError
        For an unknown key, or a ``require`` entry that is no optional input.
    """
    user = dict(config.get("report") or {})
    unknown = sorted(set(user) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"report: unknown key(s) {unknown}; known: {sorted(DEFAULTS)}")
    out = {**DEFAULTS, **user}
    bad = [r for r in out["require"] if r not in optional_inputs]
    if bad:
        raise ValueError(f"report.require: {bad} are none of the optional inputs {sorted(optional_inputs)}")
    return out

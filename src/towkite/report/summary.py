"""The report's first page: what the reproduction found, in a few sentences and one small table.

Four findings, each pointing at the section that holds its evidence: Table II's pattern against the paper (ours /
paper as ratios), the certified claim (from ``guarantee.json``, with a family-wise confidence where the certificate
has one), the firmware's size and times against the paper's, and the NMPC's speed against the solvers measured
beside it in the same run (``results/bench/nmpc.json``, when the report has it). The paper's numbers come from
:mod:`towkite.paper`. :func:`summary_data` is the one entry point; ``report.json`` stores its result as
``summary``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from towkite.paper import TEXT
from towkite.report.numbers import count, fixed, plain, sig

__all__ = ["RATIO_DIGITS", "ratio", "table2_pattern", "certified_claim", "firmware_findings", "nmpc_findings",
           "summary_data"]

#: Significant digits of an ours / paper ratio.
RATIO_DIGITS = 3
#: The order in which the summary prefers a certificate's source: the firmware's computation natively, under QEMU, then
#: the host's Python network.
SUMMARY_SOURCES = ("native", "hil", "host")


def ratio(ours: Any, paper: Any) -> float | None:
    """ours / paper, None when either is missing or the paper's is 0."""
    if ours is None or paper is None or float(paper) == 0.0:
        return None
    return float(ours) / float(paper)


def _ratio_text(value: float | None) -> str:
    return "–" if value is None else sig(value, RATIO_DIGITS)


def _row(finding: str, ours: str, paper: str, value: float | None, section: str) -> dict[str, str]:
    return {"finding": finding, "ours": ours, "paper": paper, "ratio": _ratio_text(value), "section": section}


def _find(columns: Sequence[Mapping[str, Any]], method: str, eta: str, t_c_ms: int) -> Mapping[str, Any] | None:
    for c in columns:
        p = c["paper"]
        if p["method"] == method and p["eta"] == eta and int(p["t_c_ms"]) == t_c_ms:
            return c
    return None


def table2_pattern(columns: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Table II against the paper: the thrust ratios, the backoff's thrust ratio, the network against the RNMPC,
    and the violations with and without the backoff.

    Parameters
    ----------
    columns : sequence of mapping
        :func:`towkite.report.data.table2_columns`: per paper column its ``paper`` values and our row ``ours``
        (None where no campaign matches).

    Returns
    -------
    dict
        ``sentence`` (one sentence), ``rows`` (table rows: finding, ours, paper, ratio, section) and the numbers
        behind them: ``thrust_ratio_min``, ``thrust_ratio_max``, ``matched``, ``backoff_thrust_ratio`` (RNMPC thrust
        with / without the backoff at t_c = 150 ms) and ``paper_backoff_thrust_ratio``, ``nn_thrust_ratio`` (network
        / RNMPC thrust at η = 0, t_c = 150 ms) and ``paper_nn_thrust_ratio``, ``violation_max_m`` and
        ``paper_violation_max_m`` (without backoff), ``backoff_violating`` and ``backoff_columns``.
    """
    matched = [c for c in columns if c["ours"] is not None]
    ratios = [ratio(c["ours"]["thrust_avg_kN"], c["paper"]["thrust_avg_kN"]) for c in matched]
    out: dict[str, Any] = {"matched": len(matched), "columns": len(columns),
                           "thrust_ratio_min": min(ratios) if ratios else None,
                           "thrust_ratio_max": max(ratios) if ratios else None}

    def between(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> float | None:
        # thrust of row b / thrust of row a (ours or the paper's)
        return None if a is None or b is None else ratio(b["thrust_avg_kN"], a["thrust_avg_kN"])

    rn0, rnb, nn0 = (_find(columns, m, e, 150) for m, e in (("rnmpc", "zero"), ("rnmpc", "backoff"), ("nn", "zero")))
    out["backoff_thrust_ratio"] = between(rn0 and rn0["ours"], rnb and rnb["ours"])
    out["paper_backoff_thrust_ratio"] = between(rn0 and rn0["paper"], rnb and rnb["paper"])
    out["nn_thrust_ratio"] = between(rn0 and rn0["ours"], nn0 and nn0["ours"])
    out["paper_nn_thrust_ratio"] = between(rn0 and rn0["paper"], nn0 and nn0["paper"])
    zero = [c for c in matched if c["paper"]["eta"] == "zero"]
    backoff = [c for c in matched if c["paper"]["eta"] == "backoff"]
    out["violation_max_m"] = max((float(c["ours"]["violation_max_m"]) for c in zero), default=None)
    out["paper_violation_max_m"] = max((float(c["paper"]["violation_max_m"]) for c in zero), default=None)
    out["backoff_violating"] = sum(float(c["ours"]["violation_max_m"]) > 0.0 for c in backoff)
    out["backoff_columns"] = len(backoff)
    paper_thrust = [float(c["paper"]["thrust_avg_kN"]) for c in matched]
    ours_thrust = [float(c["ours"]["thrust_avg_kN"]) for c in matched]

    def span(values: Sequence[float], fmt=lambda v: fixed(v, 1)) -> str:
        return "–" if not values else (fmt(min(values)) if min(values) == max(values)
                                       else f"{fmt(min(values))}–{fmt(max(values))}")

    r3 = _ratio_text
    rows = [
        _row(f"average thrust of the {count(len(matched))} matched columns [kN]", span(ours_thrust),
             span(paper_thrust), None, "table2") | {"ratio": span([r for r in ratios if r is not None],
                                                                  lambda v: sig(v, RATIO_DIGITS))},
        _row("RNMPC thrust with / without the backoff, t_c = 150 ms", r3(out["backoff_thrust_ratio"]),
             r3(out["paper_backoff_thrust_ratio"]),
             ratio(out["backoff_thrust_ratio"], out["paper_backoff_thrust_ratio"]), "table2"),
        _row("network / RNMPC thrust, η = 0, t_c = 150 ms", r3(out["nn_thrust_ratio"]),
             r3(out["paper_nn_thrust_ratio"]), ratio(out["nn_thrust_ratio"], out["paper_nn_thrust_ratio"]),
             "table2"),
        _row("largest violation without backoff [m]", sig(out["violation_max_m"], 2, small=1e-2),
             sig(out["paper_violation_max_m"], 4, small=1e-2),
             ratio(out["violation_max_m"], out["paper_violation_max_m"]), "table2"),
        _row("backoff columns with a violation", f"{count(out['backoff_violating'])} of {count(len(backoff))}",
             f"0 of {count(sum(c['paper']['eta'] == 'backoff' for c in columns))}", None, "table2"),
    ]
    if not matched:
        sentence = "No campaign of this run matches a column of the paper's Table II."
    else:
        parts = [f"Over the {count(len(matched))} of {count(len(columns))} Table II columns this run matches, our "
                 f"average thrust is {span([r for r in ratios if r is not None], lambda v: sig(v, RATIO_DIGITS))} × "
                 "the paper's"]
        if out["backoff_thrust_ratio"] is not None:
            parts.append(f"with the backoff the RNMPC keeps {r3(out['backoff_thrust_ratio'])} × its thrust (paper "
                         f"{r3(out['paper_backoff_thrust_ratio'])} ×)")
        if out["nn_thrust_ratio"] is not None:
            parts.append(f"without it the network flies {r3(out['nn_thrust_ratio'])} × the RNMPC's thrust (paper "
                         f"{r3(out['paper_nn_thrust_ratio'])} ×)")
        if backoff:
            parts.append(f"{count(out['backoff_violating'])} of the {count(len(backoff))} backoff columns violate "
                         f"h ≥ h_min (paper: none), and without backoff the largest violation is "
                         f"{sig(out['violation_max_m'], 2, small=1e-2)} m (paper "
                         f"{sig(out['paper_violation_max_m'], 4, small=1e-2)} m)")
        sentence = "; ".join(parts) + "."
    out["sentence"] = sentence
    out["rows"] = rows
    return out


def _confidence(value: Any) -> str:
    return "–" if value is None else f"{round(100.0 * float(value), 4):g} %"


def certified_claim(guarantee: Mapping[str, Any] | None, h_min: float,
                    section: str = "certification") -> dict[str, Any]:
    """The certified claim in one sentence: the firmware's certificate (``source: hil``) first, else the first one.

    A certificate with ``family_confidence`` gets that family-wise confidence beside its own; one whose
    ``registered`` is false is an unregistered attempt, which makes no claim.

    ``section`` is the label of the section holding the evidence (the certification section, or the backoff
    section when the report has no certification section).

    Returns
    -------
    dict
        ``sentence``, ``rows`` (table rows), ``section``, ``name``, ``registered``, ``passed`` (None without a
        certificate).
    """
    certs = list((guarantee or {}).get("certificates") or [])
    if not certs:
        sentence = ("This run made no certificate." if guarantee is not None else
                    "The certificates (guarantee.json) are not an input of this report.")
        return {"sentence": sentence, "rows": [], "section": section, "name": None, "registered": None,
                "passed": None}
    # the satisfaction claim of the firmware's own computation first: natively, then under QEMU, then the host's
    c = sorted(certs, key=lambda c: (bool(c.get("claim")), SUMMARY_SOURCES.index(c.get("source", "host"))))[0]
    who = {"native": "the firmware's C in a native loop", "hil": "the firmware in the loop"}.get(
        c.get("source"), "the host controller")
    bound = (f"P(h ≥ {plain(h_min)} m over a whole {plain(c.get('duration_s'))} s run) ≥ "
             f"{fixed(c.get('p_sat_lower'), 4)} at confidence {_confidence(c.get('confidence'))}")
    family = c.get("family_confidence")
    if family is not None:
        bound += (f" (family-wise {_confidence(family)} over the {count(c.get('family_statements'))} statements of "
                  f"family {c.get('family')})")
    covers = (f"for {who} flying network {c.get('model')} at t_c = {plain(1000.0 * float(c['t_c']))} ms, "
              f"η = {plain(c.get('eta'))} m and σ = {plain(c.get('noise_std'))} rad, on runs drawn from the config's "
              f"boxes ({count(c.get('satisfied'))} of {count(c.get('runs'))} runs kept the bound)")
    verdict = "reaches" if c.get("passed") else "does not reach"
    if c.get("registered") is False:
        sentence = (f"Certificate {c['name']} is an unregistered attempt: its bound, {bound}, {covers}, makes no "
                    f"claim, because the ledger registered no such statement; it {verdict} its target "
                    f"{plain(c.get('target'))}.")
    else:
        sentence = f"Certificate {c['name']}: {bound}, {covers}; it {verdict} its target {plain(c.get('target'))}."
    ours = f"≥ {fixed(c.get('p_sat_lower'), 4)} at {_confidence(c.get('confidence'))}"
    if family is not None:
        ours += f" (family-wise {_confidence(family)})"
    if c.get("registered") is False:
        ours += ", unregistered"
    n_paper = int(TEXT["test_runs"])
    rows = [_row(f"certified p_sat, certificate {c['name']}", ours,
                 f"no bound ({count(n_paper)} clean runs)", None, section)]
    return {"sentence": sentence, "rows": rows, "section": section, "name": c["name"],
            "registered": c.get("registered"), "passed": bool(c.get("passed"))}


def firmware_findings(size: Mapping[str, Any] | None, timing: Mapping[str, Any] | None) -> dict[str, Any]:
    """The firmware's footprint [kB, 1 kB = 1000 B] and its EKF and network times [ms at ``timing.json``'s clock]
    against the paper's."""
    rows, parts = [], []
    if size is not None:
        kb = float(size["total_bytes"]) / 1000.0
        r = ratio(kb, TEXT["footprint_kB"])
        rows.append(_row("firmware footprint [kB]", sig(kb, 3), plain(TEXT["footprint_kB"]), r, "embedded"))
        parts.append(f"a footprint of {sig(kb, 3)} kB ({_ratio_text(r)} × the paper's {plain(TEXT['footprint_kB'])} "
                     "kB)")
    if timing is not None:
        clock = plain(float(timing["clock_hz"]) / 1e6)
        for key, label, paper in (("ekf_ms_at_clock", "EKF step", TEXT["ekf_ms"]),
                                  ("nn_ms_at_clock", "network call", TEXT["nn_ms"])):
            r = ratio(timing[key], paper)
            at_paper = "" if clock == plain(TEXT["clock_MHz"]) else f" (paper at {plain(TEXT['clock_MHz'])} MHz)"
            rows.append(_row(f"{label} at {clock} MHz [ms]{at_paper}", sig(timing[key], 3), plain(paper), r,
                             "embedded"))
            parts.append(f"{sig(timing[key], 3)} ms per {label} ({_ratio_text(r)} × the paper's {plain(paper)} ms)")
    sentence = ("The firmware has " + ", ".join(parts) + ", times estimated from QEMU's instruction counts."
                if parts else "This run builds no firmware.")
    return {"sentence": sentence, "rows": rows}


def nmpc_findings(nmpc: Mapping[str, Any] | None, absent: str | None) -> dict[str, Any]:
    """The NMPC's median solve time against the solvers measured in the same benchmark (fatrop, IPOPT, do-mpc).

    ``absent`` is how to make the benchmark when the report does not have it (None: it has it).
    """
    if nmpc is None:
        how = f" (made by {absent})" if absent else ""
        return {"sentence": f"The NMPC's speed against its peers is not in this run: results/bench/nmpc.json is not "
                            f"an input of the report{how}.", "rows": [
                    _row("NMPC median solve against its peers", "not in this run", "–", None, "speed")]}
    median = nmpc.get("median_s")
    solver = str(nmpc.get("solver", "tree_ip"))
    peers = [(name, nmpc.get(key)) for name, key in (("fatrop", "fatrop_median_s"),
                                                      ("IPOPT", "baseline_ipopt_median_s"),
                                                      ("do-mpc", "dompc_median_s")) if nmpc.get(key) is not None]
    speedups = [f"{sig(float(t) / float(median), 2)}× faster than {name}" for name, t in peers if median]
    ours = f"{sig(1000.0 * float(median), 3)} ms" if median is not None else "–"
    sentence = (f"The robust NMPC ({solver}) solves in {ours} (median)"
                + (", " + ", ".join(speedups) + " on the same problems" if speedups else
                   "; no peer was measured beside it") + ".")
    ours_ms = ours.removesuffix(" ms")
    rows = [_row(f"NMPC median solve [ms], {solver} against {name}", ours_ms, sig(1000.0 * float(t), 3),
                 ratio(median, t), "speed") for name, t in peers]
    if not rows:
        rows = [_row(f"NMPC median solve [ms], {solver}", ours_ms, "–", None, "speed")]
    return {"sentence": sentence, "rows": rows}


def summary_data(columns: Sequence[Mapping[str, Any]], *, guarantee: Mapping[str, Any] | None,
                 size: Mapping[str, Any] | None, timing: Mapping[str, Any] | None, nmpc: Mapping[str, Any] | None,
                 nmpc_absent: str | None, h_min: float, claim_section: str = "certification") -> dict[str, Any]:
    """The first page's summary.

    Parameters
    ----------
    columns : sequence of mapping
        :func:`towkite.report.data.table2_columns`.
    guarantee, size, timing, nmpc : mapping or None
        ``guarantee.json``, the firmware's ``size.json`` and ``timing.json``, ``results/bench/nmpc.json`` (None:
        not an input of the report).
    nmpc_absent : str or None
        How to make ``nmpc.json`` when it is not an input.
    h_min : float
        Minimum height [m].
    claim_section : str
        The label of the section the claim points at (see :func:`certified_claim`).

    Returns
    -------
    dict
        ``table2``, ``claim``, ``firmware``, ``nmpc`` (each with its ``sentence`` and ``rows``) and ``rows``, the
        table of all of them in that order (finding, ours, paper, ratio = ours / paper, section label).
    """
    parts = {"table2": table2_pattern(columns), "claim": certified_claim(guarantee, h_min, claim_section),
             "firmware": firmware_findings(size, timing), "nmpc": nmpc_findings(nmpc, nmpc_absent)}
    rows = [r for key in ("table2", "claim", "firmware", "nmpc") for r in parts[key]["rows"]]
    return {**parts, "rows": rows}

"""Certificates: the deployed controller's P(γ_h = +1) ≥ target at a stated confidence, once, on fresh draws.

A certificate is a statement registered in the ledger (:mod:`towkite.verify.ledger`) before it flies, then one
campaign evaluated once: each of its n runs is a Bernoulli trial (γ_h = +1 iff h ≥ h_min over the whole run) and
it passes iff the exact one-sided Clopper–Pearson lower bound on p = P(γ_h = +1) at the statement's confidence
1 − δ reaches its target (:func:`towkite.verify.guarantee.clopper_pearson_lower`). For a target of 0.99 at 95 %
that is at most 4 violating runs of 1000; at δ = 0.0025, at most 1. A statement may claim another event of each
run instead (:data:`towkite.verify.ledger.CLAIMS`: a floor below h_min, or a thrust against the robust NMPC's on
the same draws, which a campaign of role ``pairing`` flies); statements on the same runs share their campaign.

The bound holds only for runs whose draws informed nothing: :func:`check_fresh_draws` refuses, while the DAG is
built, a certificate whose draw set (by seeding key) another campaign uses, another certificate uses, the ledger
lists as spent, or the ledger registered for another statement. A flown certificate that matches no registration
(another network or image than the registered one) is reported as an unregistered attempt, and the ledger's claims
do not apply to it. Every statement of a family holds together with confidence at least 1 − Σ δ over the family's
registrations (Bonferroni; no independence needed; failed statements count).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from towkite.policy.dataset import initial_model, training_campaigns
from towkite.sim.draws import draw_set_key
from towkite.verify.certified import dip_summary, run_dips
from towkite.verify.figure_eight import FigureEightRule, figure_eight_summary
from towkite.verify.guarantee import clopper_pearson_lower
from towkite.verify.labels import label_runs
from towkite.verify.ledger import STATEMENT_FIELDS, Ledger, LedgerRow, claim_problem, parse_claim

#: Campaign roles whose draws inform the design (training data, the η-sweep, validation of the network steps).
DESIGN_ROLES = ("train", "sweep", "validation")
#: The fields of a certificate in ``guarantee.json``, in order.
CERTIFICATE_FIELDS = ("name", "source", "controller", "model", "eta", "t_c", "noise_std", "duration_s",
                      "draw_set", "claim", "reference", "runs", "satisfied", "delta", "confidence", "p_sat_lower",
                      "target", "passed", "network_sha256", "image_sha256", "registered", "ledger_row", "statement",
                      "family", "family_statements", "family_confidence", "ledger_result", "reproduces")


def check_draw_keys(campaigns: Mapping[str, Mapping[str, Any]], ledger: Ledger) -> None:
    """Refuse two draw-set names with one seeding key, among the campaigns and the ledger's rows.

    Draws are seeded from :func:`towkite.sim.draws.draw_set_key`, so two such names fly the same runs: every
    draw-set check compares keys, and this check keeps a key to one name.

    Raises
    ------
    ValueError
        Naming both names, where each is used, and the fix.
    """
    names = {key: set(spelled) for key, spelled in ledger.names_by_key().items()}
    where: dict[str, str] = {r.draw_set: f"{ledger.path} row {r.row}" for r in ledger.rows}
    for name, spec in campaigns.items():
        key = draw_set_key(spec["draw_set"])
        names.setdefault(key, set()).add(spec["draw_set"])
        where.setdefault(spec["draw_set"], f"campaigns.{name}.draw_set")
    clashes = {key: sorted(spelled) for key, spelled in names.items() if len(spelled) > 1}
    if clashes:
        lines = [f"key {key}: " + ", ".join(f"{n!r} ({where[n]})" for n in spelled) for key, spelled in clashes.items()]
        raise ValueError("draw sets with different names but the same seeding key fly the same draws:\n  - "
                         + "\n  - ".join(lines) + "\nrename the campaign's draw set (campaigns.<name>.draw_set)")


def check_fresh_draws(certificates: Mapping[str, Mapping[str, Any]], campaigns: Mapping[str, Mapping[str, Any]],
                      dip_campaigns: Iterable[str], ledger: Ledger, family: Mapping[str, Any]) -> None:
    """Refuse a certificate whose draws are not fresh, by seeding key; checked while the DAG is built.

    A certificate's draw set (compared by :func:`towkite.sim.draws.draw_set_key`) must not be used by any other
    campaign (training, the sweep, validation, Table II's columns, the plain bounds, the dip campaigns) nor by
    another certificate's campaign, but for the pairing its thrust claim names (the RNMPC on its first draws, the
    same way: :func:`_claim_problems`); it must not be spent in the ledger; and if the ledger registers statements
    on it, the certificate must be one of them (the same source, controller, t_c, noise, run length, runs, claim
    and target): a registered draw set flies only the statement it was registered for. Its campaign has role
    ``certificate``.
    The ledger's registrations in the config's family must not exceed its budget.

    Parameters
    ----------
    certificates : mapping
        ``verification.certificates``: certificate name → ``{campaign, target}``, and ``claim``, ``reference``.
    campaigns : mapping
        ``campaigns``: name → config entry (``draw_set``, ``role``, the statement fields).
    dip_campaigns : iterable of str
        The campaigns the certified rule's η is computed from.
    ledger : Ledger
        The certificate ledger (``verification.ledger``).
    family : mapping
        ``verification.family``: ``name``, ``delta``, ``budget``.

    Raises
    ------
    ValueError
        Naming the certificate, its draw set, who used it (a campaign or a ledger row), and the fix.
    """
    check_draw_keys(campaigns, ledger)
    own = {entry["campaign"] for entry in certificates.values()}
    own |= {entry["reference"] for entry in certificates.values() if entry.get("reference")}
    dips = set(dip_campaigns)
    used: dict[int, list[str]] = {}
    for name, spec in campaigns.items():
        if name not in own or name in dips:
            used.setdefault(draw_set_key(spec["draw_set"]), []).append(f"campaign {name} (role {spec['role']})")
    owner: dict[int, tuple[str, str]] = {}
    problems = [p for cert, entry in certificates.items() for p in _claim_problems(cert, entry, campaigns)]
    for cert, entry in certificates.items():
        spec = campaigns[entry["campaign"]]
        draw_set, key = spec["draw_set"], draw_set_key(spec["draw_set"])
        if spec["role"] != "certificate":
            problems.append(f"certificate {cert}: campaign {entry['campaign']} has role {spec['role']!r}, not "
                            "certificate; a bound on runs that exist anyway is a plain bound "
                            "(verification.guarantee_campaigns), never a certificate")
        if key in used:
            problems.append(f"certificate {cert}: draw set {draw_set!r} is used by " + ", ".join(used[key]))
        if key in owner and owner[key][1] != entry["campaign"]:
            problems.append(f"certificate {cert}: draw set {draw_set!r} is also certificate {owner[key][0]}'s "
                            f"(campaign {owner[key][1]}); statements on the same runs share one campaign")
        owner.setdefault(key, (cert, entry["campaign"]))
        for row in ledger.by_key(key):
            if row.event == "spent":
                problems.append(f"certificate {cert}: draw set {draw_set!r} is spent: {ledger.path} row {row.row} "
                                f"({row.note})")
        registered = [r for r in ledger.registrations() if r.draw_key == key]
        if registered and not any(_same_statement(r, entry, campaigns) for r in registered):
            r = registered[-1]
            problems.append(f"certificate {cert}: draw set {draw_set!r} is registered in {ledger.path} row {r.row} "
                            f"for statement {r.statement!r} ({_describe(r.statement_values())}), and this "
                            f"certificate is another ({_describe(statement_of(entry, campaigns))})")
    budget = int(family["budget"])
    count = len(ledger.family_statements(family["name"]))
    if count > budget:
        problems.append(f"{ledger.path} registers {count} statements in family {family['name']!r}, over its budget "
                        f"of {budget} (verification.family.budget): a new family needs a new, stated budget")
    if problems:
        raise ValueError("a certificate needs draws that nothing else has seen:\n  - " + "\n  - ".join(problems)
                         + "\ngive its campaign a draw set of its own (campaigns.<name>.draw_set, a new name) and "
                         "register its statement in the ledger before it flies")


def _claim_problems(cert: str, entry: Mapping[str, Any], campaigns: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """A certificate's claim and its reference campaign fit together (a thrust claim has one, no other claim does)."""
    claim, reference = entry.get("claim", ""), entry.get("reference")
    wrong = claim_problem(claim)
    if wrong:
        return [f"certificate {cert}: {wrong}"]
    if not claim.startswith("thrust:"):
        return [f"certificate {cert}: a reference campaign ({reference}) belongs to a thrust claim only"] if reference \
            else []
    if not reference:
        return [f"certificate {cert}: claim {claim!r} compares with the robust NMPC on the same draws; name its "
                "campaign (verification.certificates.<name>.reference, a campaign of role pairing)"]
    if reference not in campaigns:
        return [f"certificate {cert}: reference {reference!r} is not a campaign"]
    ref, spec = campaigns[reference], campaigns[entry["campaign"]]
    problems = []
    if ref["role"] != "pairing" or ref["controller"] != "rnmpc":
        problems.append(f"certificate {cert}: reference {reference} must be an RNMPC campaign of role pairing")
    for key in ("draw_set", "t_c", "noise_std", "duration", "eta"):
        if ref[key] != spec[key]:
            problems.append(f"certificate {cert}: reference {reference} flies {key} {ref[key]!r}, its certificate "
                            f"campaign {entry['campaign']} {spec[key]!r}: a pairing flies the same draws the same way")
    if int(ref["runs"]) > int(spec["runs"]):
        problems.append(f"certificate {cert}: reference {reference} flies {ref['runs']} runs, more than the "
                        f"{spec['runs']} of {entry['campaign']}")
    return problems


def statement_runs(entry: Mapping[str, Any], campaigns: Mapping[str, Mapping[str, Any]]) -> int:
    """The runs a certificate's statement counts: its campaign's, or for a thrust claim its reference's (the
    certificate's first runs, which the RNMPC flies too)."""
    return int(campaigns[entry.get("reference") or entry["campaign"]]["runs"])


def statement_of(entry: Mapping[str, Any], campaigns: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The :data:`towkite.verify.ledger.STATEMENT_FIELDS` of a certificate's config entry
    (``verification.certificates.<name>``) and its campaign's."""
    spec = campaigns[entry["campaign"]]
    return {"source": spec["source"], "controller": spec["controller"], "t_c": float(spec["t_c"]),
            "noise_std": float(spec["noise_std"]), "duration_s": float(spec["duration"]),
            "runs": statement_runs(entry, campaigns), "claim": entry.get("claim", ""),
            "target": float(entry["target"])}


def _same_statement(row: LedgerRow, entry: Mapping[str, Any], campaigns: Mapping[str, Mapping[str, Any]]) -> bool:
    ours = statement_of(entry, campaigns)
    return all(_equal(row.statement_values()[k], ours[k]) for k in STATEMENT_FIELDS)


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return a is not None and b is not None and abs(float(a) - float(b)) <= 1e-12 * max(1.0, abs(float(b)))
    return a == b


def _describe(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} {v}" for k, v in values.items())


def match_registration(ledger: Ledger, entry: Mapping[str, Any], campaigns: Mapping[str, Mapping[str, Any]],
                       network_sha256: str | None, image_sha256: str | None) -> LedgerRow | None:
    """The registration a flown certificate (config entry ``entry``) is, or None for an unregistered attempt.

    A registration matches when its draw set's key, its statement fields and what flew agree: the network's
    ``weights.json`` SHA-256, and for a registration that states a firmware image, the image's SHA-256 too.
    """
    key = draw_set_key(campaigns[entry["campaign"]]["draw_set"])
    for row in ledger.registrations():
        if row.draw_key != key or not _same_statement(row, entry, campaigns):
            continue
        if not row.network_sha256 or row.network_sha256 != network_sha256:
            continue
        if row.image_sha256 and row.image_sha256 != image_sha256:
            continue
        return row
    return None


def check_certification(config: Mapping[str, Any]) -> None:
    """The certification's campaigns fit their purpose; checked while the DAG is built.

    - a dip campaign is a host RNMPC campaign flying a fixed or drawn η (not the backoff it proposes);
    - a certificate or validation campaign flies one η (a number or the backoff), not a per-run draw;
    - a network certificate flies the deployed network, ``firmware.primary_model``;
    - a validation campaign flies draws its network was not trained on: none of the draw sets of the training
      campaigns of its model and of the models it was fine-tuned from (``init``), so that a step which selects its
      runs from one validation is judged on another.

    Raises
    ------
    ValueError
        Naming every campaign that does not, and the fix.
    """
    campaigns, ver = config["campaigns"], config["verification"]
    deployed = config["firmware"]["primary_model"]
    problems = []
    for name in ver["certified"]["dip_campaigns"]:
        spec = campaigns[name]
        if spec["controller"] != "rnmpc" or spec["eta"] == "backoff":
            problems.append(f"verification.certified.dip_campaigns: {name} must be an RNMPC campaign with a fixed or "
                            f"drawn η (got controller {spec['controller']!r}, eta {spec['eta']!r})")
    checked = {entry["campaign"]: f"certificate {cert}" for cert, entry in ver["certificates"].items()}
    checked.update({n: "validation campaign" for n, c in campaigns.items() if c["role"] == "validation"})
    for name, what in checked.items():
        spec = campaigns[name]
        if isinstance(spec["eta"], Mapping):
            problems.append(f"{what} {name}: eta must be one η for every run (a number or backoff), "
                            f"got {spec['eta']!r}")
    for cert, entry in ver["certificates"].items():
        spec = campaigns[entry["campaign"]]
        if spec["controller"] in ("nn", "nnq") and spec.get("model") != deployed:
            problems.append(f"certificate {cert}: campaign {entry['campaign']} flies model {spec.get('model')!r}, "
                            f"not the deployed firmware.primary_model = {deployed!r}")
    for name, spec in campaigns.items():
        if spec["role"] == "validation" and spec.get("model"):
            trained = training_draw_sets(config, spec["model"])
            if spec["draw_set"] in trained:
                problems.append(f"validation campaign {name}: network {spec['model']} was trained on draw set "
                                f"{spec['draw_set']!r} (campaign {trained[spec['draw_set']]}); give the validation "
                                "a draw set of its own")
    if problems:
        raise ValueError("the certification's campaigns do not fit:\n  - " + "\n  - ".join(problems)
                         + "\nfix the campaigns (campaigns.<name>) or the lists that name them (verification)")


def training_draw_sets(config: Mapping[str, Any], model: str) -> dict[str, str]:
    """Draw set → the campaign that trained ``model`` on it, through the models it was fine-tuned from (``init``)."""
    seen: dict[str, str] = {}
    visited: set[str] = set()
    while model and model not in visited:  # a circle of init is the training rules' error, not this check's
        visited.add(model)
        for campaign in training_campaigns(config, model):
            seen.setdefault(config["campaigns"][campaign]["draw_set"], campaign)
        model = initial_model(config, model)
    return seen


def claim_trials(claim: str, table: pd.DataFrame, *, h_min: float, t_e: float, n_steps: int, campaign: str,
                 reference: pd.DataFrame | None = None, reference_campaign: str | None = None) -> pd.Series:
    """Each run's trial of a claim (:data:`towkite.verify.ledger.CLAIMS`): run → True where the claim held.

    ``""``: h ≥ h_min at every step; ``floor:<m>``: h ≥ h_min − m at every step; ``thrust:<r>``: the run's mean
    ``thrust_kN`` ≥ r × the reference table's (the RNMPC on the same draws), over the reference's runs, which the
    certificate's table must hold too.

    Raises
    ------
    ValueError
        A run of the wrong length, a thrust claim without its reference or with runs the certificate lacks.
    """
    kind, value = parse_claim(claim)
    if kind in ("", "floor"):  # the floor's value lowers h_min; the satisfaction claim's is 0
        labels = label_runs(table, h_min=h_min - value, window_s=None, t_e=t_e, n_steps=n_steps, campaign=campaign)
        return (labels["gamma"] > 0).rename("held")
    if reference is None:
        raise ValueError(f"campaign {campaign}: claim {claim!r} needs the robust NMPC's table of the same draws")
    ours, theirs = (_mean_thrust(t, n_steps, c) for t, c in ((table, campaign), (reference, reference_campaign)))
    missing = theirs.index.difference(ours.index)
    if len(missing):
        raise ValueError(f"campaign {campaign} lacks runs {list(missing[:5])} that its reference "
                         f"{reference_campaign} flew; the pairing flies the certificate's first runs")
    return (ours.loc[theirs.index] >= value * theirs).rename("held")


def _mean_thrust(table: pd.DataFrame, n_steps: int, campaign: str | None) -> pd.Series:
    runs = table.groupby("run")["thrust_kN"]
    size = runs.size()
    wrong = size[size != n_steps]
    if len(wrong):
        raise ValueError(f"campaign {campaign}: run {wrong.index[0]} has {wrong.iloc[0]} rows, not the {n_steps} "
                         "steps of its duration; rebuild it")
    return runs.mean()


def certificate(name: str, spec: Mapping[str, Any], table: pd.DataFrame, *, h_min: float, delta: float,
                target: float, n_steps: int, t_e: float, eta: float, campaign: str,
                network_sha256: str | None = None, claim: str = "", runs: int | None = None,
                reference: pd.DataFrame | None = None, reference_campaign: str | None = None) -> dict[str, Any]:
    """One certificate's bound from its campaign's table (the ledger's fields are added by :func:`certification`).

    Parameters
    ----------
    name : str
        Certificate name (``host``, ``native_150``, …).
    spec : mapping
        The campaign's config entry.
    table : pandas.DataFrame
        Its rows (``run``, ``t``, ``height_m``, ``eta``; ``thrust_kN`` for a thrust claim).
    h_min : float
        Minimal height [m].
    delta : float
        The statement's risk δ: the bound holds with confidence 1 − δ.
    target : float
        The probability the bound must reach, in (0, 1).
    n_steps : int
        Steps of every run (duration / t_e).
    t_e : float
        Row step [s].
    eta : float
        The η the runs flew [m] (from the table's record).
    campaign : str
        Campaign name (for errors).
    network_sha256 : str, optional
        SHA-256 of the weights.json of the network it flew (on the host, or generated into the firmware).
    claim : str, optional
        The event each run is a trial of (:func:`claim_trials`); the default is h ≥ h_min throughout.
    runs : int, optional
        The trials the statement counts (its reference's runs for a thrust claim); the campaign's runs by default.
    reference, reference_campaign : DataFrame and str, optional
        A thrust claim's RNMPC table on the same draws (``run``, ``thrust_kN``) and its campaign.

    Returns
    -------
    dict
        ``name`` … ``network_sha256`` of :data:`CERTIFICATE_FIELDS`, ``passed`` = ``p_sat_lower >= target``;
        ``satisfied`` counts the runs where the claim held and ``p_sat_lower`` bounds the claim's probability.
    """
    if not 0.0 < target < 1.0:
        raise ValueError(f"verification.certificates.{name}.target = {target!r} must lie strictly between 0 and 1")
    held = claim_trials(claim, table, h_min=h_min, t_e=t_e, n_steps=n_steps, campaign=campaign,
                        reference=reference, reference_campaign=reference_campaign)
    n = int(len(held))
    expected = int(spec["runs"]) if runs is None else int(runs)
    if n != expected:
        raise ValueError(f"certificate {name}: campaign {reference_campaign or campaign} has {n} runs, its config "
                         f"says {expected}; rebuild it (a certificate's run count is fixed before it runs)")
    k = int(held.sum())
    lower = clopper_pearson_lower(k, n, 1.0 - float(delta))
    return {
        "name": name, "source": spec["source"], "controller": spec["controller"], "model": spec.get("model"),
        "eta": float(eta), "t_c": float(spec["t_c"]), "noise_std": float(spec["noise_std"]),
        "duration_s": float(spec["duration"]), "draw_set": spec["draw_set"], "claim": claim,
        "reference": reference_campaign, "runs": n, "satisfied": k,
        "delta": float(delta), "confidence": 1.0 - float(delta), "p_sat_lower": lower, "target": float(target),
        "passed": bool(lower >= target), "network_sha256": network_sha256,
    }


def ledger_fields(cert: Mapping[str, Any], registration: LedgerRow | None, ledger: Ledger,
                  image_sha256: str | None) -> dict[str, Any]:
    """What the ledger says of a flown certificate: the registration it reproduces (or none) and its family.

    Returns
    -------
    dict
        ``image_sha256``; ``registered``; ``ledger_row``, ``statement``, ``family``, ``family_statements`` (how many
        the family registers), ``family_confidence`` (1 − Σ δ over them), each None when unregistered;
        ``ledger_result`` (the registration's result row: ``row``, ``violated``, ``passed``, or None before it
        flew) and ``reproduces`` (whether this flight's violated count and verdict equal that row's; None without
        one).
    """
    fields = {"image_sha256": image_sha256, "registered": registration is not None, "ledger_row": None,
              "statement": None, "family": None, "family_statements": None, "family_confidence": None,
              "ledger_result": None, "reproduces": None}
    if registration is None:
        return fields
    result = ledger.result_of(registration)
    fields.update(ledger_row=registration.row, statement=registration.statement, family=registration.family,
                  family_statements=len(ledger.family_statements(registration.family)),
                  family_confidence=ledger.family_confidence([registration.family]))
    if result is not None:
        violated = int(cert["runs"]) - int(cert["satisfied"])
        fields["ledger_result"] = {"row": result.row, "violated": result.violated, "passed": result.passed}
        fields["reproduces"] = bool(violated == result.violated and bool(cert["passed"]) == result.passed)
    return fields


def joint_claim(certificates: list[Mapping[str, Any]], names: Iterable[str], ledger: Ledger) -> dict[str, Any]:
    """The certificates ``names`` together: all hold with confidence ≥ 1 − Σ δ over the registrations of their
    families (Bonferroni over every statement that could have been deployed, failed ones included).

    Only registered certificates make a claim: a joint claim with an unregistered member is not made.

    Returns
    -------
    dict
        ``names``, ``families``, ``confidence`` (None when a member is unregistered), ``registered``, ``passed``
        (all of them registered and passed).
    """
    by_name = {c["name"]: c for c in certificates}
    names = list(names)
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"verification.joint_certificates names {missing}, which are not certificates "
                         f"(defined: {sorted(by_name)})")
    members = [by_name[n] for n in names]
    registered = all(c["registered"] for c in members)
    families = list(dict.fromkeys(c["family"] for c in members if c["family"]))
    return {"names": names, "families": families,
            "confidence": ledger.family_confidence(families) if registered else None,
            "registered": registered, "passed": registered and all(c["passed"] for c in members)}


def family_summary(ledger: Ledger, family: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Each family of the ledger: its statements, the flights they made (distinct commits), their total risk and
    its family-wise confidence.

    The config's family (``verification.family``) is listed even before it registers anything, with its budget.
    """
    names = ledger.families()
    if family["name"] not in names:
        names.append(family["name"])
    out = []
    for name in names:
        rows = ledger.family_statements(name)
        current = name == family["name"]
        out.append({"family": name, "current": current, "statements": len(rows),
                    "flights": len({r.commit for r in rows}),
                    "deltas": sorted({float(r.delta) for r in rows}), "risk": math.fsum(float(r.delta) for r in rows),
                    "confidence": ledger.family_confidence([name]),
                    "flown": sum(ledger.result_of(r) is not None for r in rows),
                    "budget": int(family["budget"]) if current else None,
                    "delta": float(family["delta"]) if current else None})
    return out


def certification(
    certificates: Mapping[str, Mapping[str, Any]],
    tables: Mapping[str, pd.DataFrame],
    records: Mapping[str, Mapping[str, Any]],
    specs: Mapping[str, Mapping[str, Any]],
    steps: Mapping[str, int],
    validation: Iterable[str],
    joint: Iterable[str],
    psat: Mapping[str, Any],
    *,
    h_min: float,
    t_e: float,
    ledger: Ledger,
    family: Mapping[str, Any],
    images: Mapping[str, str | None],
    figure_eight: FigureEightRule | None = None,
) -> dict[str, Any]:
    """The certification sections of ``guarantee.json``.

    Parameters
    ----------
    certificates : mapping
        ``verification.certificates`` (name → ``{campaign, target}``, and ``claim``, ``reference``).
    tables : mapping
        Campaign → rows (``run``, ``t``, ``height_m``, ``eta``) of every certificate and validation campaign, and
        of each thrust claim's reference (``run``, ``thrust_kN``; its certificate's table has ``thrust_kN`` too).
    records : mapping
        Campaign → the table's record (:func:`towkite.sim.records.read_record`): the η it flew and the network's
        SHA-256.
    specs, steps : mapping
        Campaign → config entry, and → steps per run (the references' entries among them).
    validation : iterable of str
        The validation campaigns, one per network step, in order.
    joint : iterable of str
        ``verification.joint_certificates``.
    psat : mapping
        ``psat.json`` (the rule, both η and the RNMPC's largest dip).
    h_min, t_e : float
        Minimal height [m], row step [s].
    ledger : Ledger
        The certificate ledger: a certificate that is a registered statement is bounded at its registered δ; any
        other is an unregistered attempt, bounded at the family's δ and making no claim.
    family : mapping
        ``verification.family`` (``name``, ``delta``, ``budget``).
    images : mapping
        Certificate campaign → SHA-256 of the firmware image it flew (None on the host).
    figure_eight : FigureEightRule, optional
        When given, every certificate and progress entry has ``figure_eight``, its runs that lost the figure-eight
        (:func:`towkite.verify.figure_eight.figure_eight_summary`; the tables then need ``psi``).

    Returns
    -------
    dict
        ``certificates`` (list, :data:`CERTIFICATE_FIELDS` each), ``joint`` (:func:`joint_claim`), ``families``
        (:func:`family_summary`), ``progress`` (per validation campaign: model, draw set, η, runs, violated, worst
        dip, 99 % and 99.9 % dip quantiles [m], and the dips), ``rule`` (the rule, both η, the RNMPC's largest dip).
    """
    certs = []
    for name, entry in certificates.items():
        campaign, spec, reference = entry["campaign"], specs[entry["campaign"]], entry.get("reference")
        network = records[campaign].get("network_sha256")
        registration = match_registration(ledger, entry, specs, network, images.get(campaign))
        delta = float(registration.delta) if registration is not None else float(family["delta"])
        cert = certificate(name, spec, tables[campaign], h_min=h_min, delta=delta, target=float(entry["target"]),
                           n_steps=int(steps[campaign]), t_e=t_e, eta=float(records[campaign]["eta_used"]),
                           campaign=campaign, network_sha256=network, claim=entry.get("claim", ""),
                           runs=statement_runs(entry, specs), reference=tables.get(reference) if reference else None,
                           reference_campaign=reference)
        cert.update(ledger_fields(cert, registration, ledger, images.get(campaign)))
        certs.append({key: cert[key] for key in CERTIFICATE_FIELDS})
        if figure_eight is not None:
            certs[-1]["figure_eight"] = figure_eight_summary(tables[campaign], figure_eight)
    progress = []
    for campaign in validation:
        labels = label_runs(tables[campaign], h_min=h_min, window_s=None, t_e=t_e, n_steps=int(steps[campaign]),
                            campaign=campaign)
        dips = run_dips(labels["eta"].to_numpy(), labels["robustness"].to_numpy())
        progress.append({"campaign": campaign, "model": specs[campaign].get("model"),
                         "draw_set": specs[campaign].get("draw_set"),
                         **dip_summary(dips, float(records[campaign]["eta_used"])),
                         "dips_m": [float(d) for d in dips]})
        if figure_eight is not None:
            progress[-1]["figure_eight"] = figure_eight_summary(tables[campaign], figure_eight)
    certified = psat.get("certified") or {}
    return {
        "certificates": certs,
        "joint": joint_claim(certs, joint, ledger),
        "families": family_summary(ledger, family),
        "ledger": ledger.path,
        "progress": progress,
        "rule": {"rule": psat.get("rule"), "eta": psat.get("eta"), "eta_paper": psat.get("eta_paper"),
                 "eta_certified": psat.get("eta_certified"), "rnmpc_largest_dip_m": certified.get("largest_dip_m")},
    }


def plot_dips(psat: Mapping[str, Any], sections: Mapping[str, Any], path: str) -> None:
    """The dip distributions: P(dip > d) of the RNMPC's dip campaigns and of each network step, with the η flown.

    A run violates h ≥ h_min iff its dip exceeds the η it flew, so where a curve crosses the η line is its
    violation rate. Written atomically, without PNG metadata (:func:`towkite.plotting.save_png`).
    """
    from towkite.plotting import plt, save_png

    fig, ax = plt.subplots(figsize=(6.4, 3.6), layout="constrained")

    def survival(dips, **style):
        d = np.sort(np.asarray(dips, dtype=float))
        n = d.size
        ax.step(d, 1.0 - np.arange(1, n + 1) / (n + 1), where="post", **style)

    certified = psat.get("certified") or {}
    if certified.get("dips"):
        survival([r["dip_m"] for r in certified["dips"]], color="k", lw=1.6,
                 label=f"robust NMPC, {len(certified['dips'])} runs ({', '.join(certified['dip_campaigns'])})")
    for step in sections["progress"]:
        survival(step["dips_m"], lw=1.1, label=f"{step['model']}, {step['runs']} runs ({step['campaign']})")
    ax.axvline(float(psat["eta"]), color="tab:purple", ls="-.", lw=1.2, label=f"η flown = {psat['eta']:g} m")
    if psat.get("eta_paper") is not None and psat.get("eta_paper") != psat["eta"]:
        ax.axvline(float(psat["eta_paper"]), color="0.5", ls=":", lw=1.0,
                   label=f"paper's rule η = {psat['eta_paper']:g} m")
    ax.set_yscale("log")
    ax.set_xlabel(r"dip $d = \eta - \min_t\,(h - h_\mathrm{min})$ [m]")
    ax.set_ylabel("fraction of runs with a larger dip")
    ax.legend(fontsize=7, loc="lower left")
    save_png(fig, path)

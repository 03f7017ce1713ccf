"""Certificates: the deployed controller's P(γ_h = +1) ≥ target at a stated confidence, once, on fresh draws.

A certificate is one campaign evaluated once: each of its n runs is a Bernoulli trial (γ_h = +1 iff h ≥ h_min over
the whole run) and it passes iff the exact one-sided Clopper–Pearson lower bound on p = P(γ_h = +1) at the
configured confidence is at least its target (:func:`towkite.verify.guarantee.clopper_pearson_lower`). For a
target of 0.99 at 95 % that is at most 4 violating runs of 1000, and none of 300.

The bound holds only for runs whose draws informed nothing: :func:`check_fresh_draws` refuses, while the DAG is
built, a certificate whose draw set a training, sweep, validation or dip campaign used, another certificate
uses, or the config lists as spent (draws an earlier design choice was made on). Several certificates hold
jointly with confidence at least 1 − Σ δ_i (Bonferroni; no independence needed).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from towkite.policy.dataset import initial_model, training_campaigns
from towkite.verify.certified import dip_summary, run_dips
from towkite.verify.guarantee import clopper_pearson_lower
from towkite.verify.labels import label_runs

#: Campaign roles whose draws inform the design (training data, the η-sweep, validation of the network steps).
DESIGN_ROLES = ("train", "sweep", "validation")
#: The fields of a certificate in ``guarantee.json``, in order.
CERTIFICATE_FIELDS = ("name", "source", "controller", "model", "eta", "t_c", "noise_std", "duration_s",
                      "draw_set", "runs", "satisfied", "confidence", "p_sat_lower", "target", "passed", "fresh",
                      "network_sha256")


def check_fresh_draws(certificates: Mapping[str, Mapping[str, Any]], campaigns: Mapping[str, Mapping[str, Any]],
                      dip_campaigns: Iterable[str], spent: Iterable[str]) -> None:
    """Refuse a certificate whose draws are not fresh.

    A draw set is used by every campaign on it that is not itself a certificate's (training, the sweep, the
    validation steps, Table II's columns, the plain bounds), by the dip campaigns, and by ``spent``. A certificate
    marked ``fresh: false`` (a bound reported on runs that exist anyway, e.g. the RNMPC's Table II runs) is not
    checked, and says so in ``guarantee.json``.

    Parameters
    ----------
    certificates : mapping
        ``verification.certificates``: certificate name → ``{campaign, target, fresh}``.
    campaigns : mapping
        ``campaigns``: name → config entry (``draw_set``, ``role``).
    dip_campaigns : iterable of str
        The campaigns the certified rule's η is computed from.
    spent : iterable of str
        ``verification.spent_draw_sets``.

    Raises
    ------
    ValueError
        Naming the certificate, its draw set, who else used it, and the fix.
    """
    own = {entry["campaign"] for entry in certificates.values() if entry["fresh"]}
    dips = set(dip_campaigns)
    used: dict[str, list[str]] = {}
    for name, spec in campaigns.items():
        if name not in own or name in dips:
            used.setdefault(spec["draw_set"], []).append(f"campaign {name} (role {spec['role']})")
    for draw_set in spent:
        used.setdefault(draw_set, []).append("verification.spent_draw_sets (it informed earlier design choices)")
    owner: dict[str, str] = {}
    problems = []
    for cert, entry in certificates.items():
        if not entry["fresh"]:
            continue
        draw_set = campaigns[entry["campaign"]]["draw_set"]
        if draw_set in used:
            problems.append(f"certificate {cert}: draw set {draw_set!r} is used by " + ", ".join(used[draw_set]))
        if draw_set in owner:
            problems.append(f"certificate {cert}: draw set {draw_set!r} is also certificate {owner[draw_set]}'s")
        owner.setdefault(draw_set, cert)
    if problems:
        raise ValueError("a certificate needs draws that nothing else has seen:\n  - " + "\n  - ".join(problems)
                         + "\ngive its campaign a draw set of its own (campaigns.<name>.draw_set, a new name)")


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


def certificate(name: str, spec: Mapping[str, Any], table: pd.DataFrame, *, h_min: float, confidence: float,
                target: float, n_steps: int, t_e: float, eta: float, campaign: str, fresh: bool = True,
                network_sha256: str | None = None) -> dict[str, Any]:
    """One certificate from its campaign's table.

    Parameters
    ----------
    name : str
        Certificate name (``host``, ``hil``, ``rnmpc``).
    spec : mapping
        The campaign's config entry.
    table : pandas.DataFrame
        Its rows (``run``, ``t``, ``height_m``, ``eta``).
    h_min : float
        Minimal height [m].
    confidence : float
        1 − δ.
    target : float
        The p_sat the bound must reach, in (0, 1).
    n_steps : int
        Steps of every run (duration / t_e).
    t_e : float
        Row step [s].
    eta : float
        The η the runs flew [m] (from the table's record).
    campaign : str
        Campaign name (for errors).
    fresh : bool
        Whether its draws were checked fresh (:func:`check_fresh_draws`).
    network_sha256 : str, optional
        SHA-256 of the weights.json of the network it flew (on the host, or generated into the firmware).

    Returns
    -------
    dict
        The :data:`CERTIFICATE_FIELDS`, ``passed`` = ``p_sat_lower >= target``.
    """
    if not 0.0 < target < 1.0:
        raise ValueError(f"verification.certificates.{name}.target = {target!r} must lie strictly between 0 and 1")
    labels = label_runs(table, h_min=h_min, window_s=None, t_e=t_e, n_steps=n_steps, campaign=campaign)
    n = int(len(labels))
    if n != int(spec["runs"]):
        raise ValueError(f"certificate {name}: campaign {campaign} has {n} runs, its config says {spec['runs']}; "
                         "rebuild it (a certificate's run count is fixed before it runs)")
    k = int((labels["gamma"] > 0).sum())
    lower = clopper_pearson_lower(k, n, confidence)
    values = {
        "name": name, "source": spec["source"], "controller": spec["controller"], "model": spec.get("model"),
        "eta": float(eta), "t_c": float(spec["t_c"]), "noise_std": float(spec["noise_std"]),
        "duration_s": float(spec["duration"]), "draw_set": spec["draw_set"], "runs": n, "satisfied": k,
        "confidence": float(confidence), "p_sat_lower": lower, "target": float(target),
        "passed": bool(lower >= target), "fresh": bool(fresh), "network_sha256": network_sha256,
    }
    return {key: values[key] for key in CERTIFICATE_FIELDS}


def joint_claim(certificates: list[Mapping[str, Any]], names: Iterable[str]) -> dict[str, Any]:
    """The certificates ``names`` together: all hold with confidence ≥ 1 − Σ δ_i (Bonferroni).

    Returns
    -------
    dict
        ``names``, ``confidence`` (1 − Σ δ_i, floored at 0), ``passed`` (all of them passed).
    """
    by_name = {c["name"]: c for c in certificates}
    names = list(names)
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"verification.joint_certificates names {missing}, which are not certificates "
                         f"(defined: {sorted(by_name)})")
    delta = sum(1.0 - float(by_name[n]["confidence"]) for n in names)
    return {"names": names, "confidence": max(0.0, 1.0 - delta), "passed": all(by_name[n]["passed"] for n in names)}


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
    confidence: float,
    t_e: float,
) -> dict[str, Any]:
    """The certification sections of ``guarantee.json``.

    Parameters
    ----------
    certificates : mapping
        ``verification.certificates`` (name → ``{campaign, target}``).
    tables : mapping
        Campaign → rows (``run``, ``t``, ``height_m``, ``eta``) of every certificate and validation campaign.
    records : mapping
        Campaign → the table's record (:func:`towkite.sim.records.read_record`): the η it flew and the network's
        SHA-256.
    specs, steps : mapping
        Campaign → config entry, and → steps per run.
    validation : iterable of str
        The validation campaigns, one per network step, in order.
    joint : iterable of str
        ``verification.joint_certificates``.
    psat : mapping
        ``psat.json`` (the rule, both η and the RNMPC's largest dip).
    h_min, confidence, t_e : float
        Minimal height [m], 1 − δ, row step [s].

    Returns
    -------
    dict
        ``certificates`` (list, :data:`CERTIFICATE_FIELDS` each), ``joint`` (:func:`joint_claim`), ``progress``
        (per validation campaign: model, draw set, η, runs, violated, worst dip, 99 % and 99.9 % dip quantiles [m], and
        the dips), ``rule`` (the rule, both η, the RNMPC's largest dip).
    """
    certs = []
    for name, entry in certificates.items():
        campaign = entry["campaign"]
        certs.append(certificate(name, specs[campaign], tables[campaign], h_min=h_min, confidence=confidence,
                                 target=float(entry["target"]), n_steps=int(steps[campaign]), t_e=t_e,
                                 eta=float(records[campaign]["eta_used"]), campaign=campaign,
                                 fresh=bool(entry["fresh"]), network_sha256=records[campaign].get("network_sha256")))
    progress = []
    for campaign in validation:
        labels = label_runs(tables[campaign], h_min=h_min, window_s=None, t_e=t_e, n_steps=int(steps[campaign]),
                            campaign=campaign)
        dips = run_dips(labels["eta"].to_numpy(), labels["robustness"].to_numpy())
        progress.append({"campaign": campaign, "model": specs[campaign].get("model"),
                         "draw_set": specs[campaign].get("draw_set"),
                         **dip_summary(dips, float(records[campaign]["eta_used"])),
                         "dips_m": [float(d) for d in dips]})
    certified = psat.get("certified") or {}
    return {
        "certificates": certs,
        "joint": joint_claim(certs, joint),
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

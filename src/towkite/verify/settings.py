"""The ``verification:`` section of the config as a typed settings object."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from towkite.verify.figure_eight import FigureEightRule

#: The keys of ``verification:`` that the η-sweep fit uses (rule ``fit_psat`` takes only these as params, so
#: editing the guarantee's settings does not refit p_sat).
PSAT_KEYS = ("rule", "window_s", "eta_grid_m", "eta_override", "curve", "random_state", "certified", "confidence")
#: The backoff rules: ``certified`` (the largest RNMPC dip plus a margin, towkite.verify.certified) and ``paper``
#: (the largest violating η of the sweep, towkite.verify.backoff).
RULES = ("certified", "paper")


@dataclass(frozen=True)
class VerificationSettings:
    """The ``verification:`` section, after the schema checked each value (types, ranges, finiteness).

    Attributes
    ----------
    rule : str
        Which rule's η flows into the backoff campaigns, one of :data:`RULES`.
    certified : mapping
        The certified rule: ``dip_campaigns`` (RNMPC campaigns whose whole-run dips propose η), ``margin_m``
        (the network's allowance [m]), ``tail_quantile`` (of the tail check).
    certificates : mapping
        Certificate name → ``{campaign, target}``.
    joint_certificates : tuple of str
        The certificates stated jointly (Bonferroni).
    ledger : str
        Path of the certificate ledger (:mod:`towkite.verify.ledger`), relative to the working directory.
    family : mapping
        The family new statements register in: ``name``, ``delta`` (each statement's risk), ``budget`` (how many
        statements it may register; together they hold with confidence ≥ 1 − budget × delta).
    figure_eight : FigureEightRule
        When a run has lost its figure-eight (:mod:`towkite.verify.figure_eight`).
    sweep_campaign : str
        Campaign whose merged table is the η-sweep (one η per run).
    window_s : float
        γ_h = +1 iff h ≥ h_min on t ∈ [0, window_s) [s].
    eta_grid_m : float
        The backoff is the smallest multiple of this strictly above η_sat [m].
    eta_override : float or None
        A pinned backoff [m], or None to use the computed one.
    curve : mapping
        ``eta_min``, ``eta_max``, ``step`` of the grid p_sat(η) is evaluated on [m].
    random_state : int
        Seed of the SVM's Platt-scaling CV and the GP optimizer restarts.
    guarantee_campaigns : tuple of str
        Campaigns that get a Clopper–Pearson bound.
    confidence : float
        1 − δ of those bounds.
    runs_needed : tuple of mapping
        ``{epsilon, delta}`` pairs of the runs-needed table.
    """

    rule: str
    certified: Mapping[str, Any]
    certificates: Mapping[str, Mapping[str, Any]]
    joint_certificates: tuple[str, ...]
    ledger: str
    family: Mapping[str, Any]
    figure_eight: FigureEightRule
    sweep_campaign: str
    window_s: float
    eta_grid_m: float
    eta_override: float | None
    curve: Mapping[str, float]
    random_state: int
    guarantee_campaigns: tuple[str, ...]
    confidence: float
    runs_needed: tuple[Mapping[str, float], ...]

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> "VerificationSettings":
        """Build from the validated ``verification:`` section; checks what the schema cannot express.

        Raises
        ------
        ValueError
            ``curve.eta_min`` not below ``curve.eta_max``.
        """
        curve = dict(section["curve"])
        if not curve["eta_min"] < curve["eta_max"]:
            raise ValueError(f"verification.curve: eta_min = {curve['eta_min']!r} must be < "
                             f"eta_max = {curve['eta_max']!r}")
        override = section["eta_override"]
        if section["rule"] not in RULES:
            raise ValueError(f"verification.rule = {section['rule']!r} must be one of {RULES}")
        family = section["family"]
        if family["budget"] * family["delta"] >= 1.0:
            raise ValueError(f"verification.family: budget {family['budget']} x delta {family['delta']} >= 1 leaves "
                             "the family no confidence; lower the budget or the delta")
        certified = dict(section["certified"])
        certified["dip_campaigns"] = tuple(certified["dip_campaigns"])
        certificates = {name: dict(entry) for name, entry in section["certificates"].items()}
        unknown = [n for n in section["joint_certificates"] if n not in certificates]
        if unknown:
            raise ValueError(f"verification.joint_certificates names {unknown}, which are not keys of "
                             f"verification.certificates (defined: {sorted(certificates)})")
        return cls(
            rule=section["rule"],
            certified=certified,
            certificates=certificates,
            joint_certificates=tuple(section["joint_certificates"]),
            ledger=str(section["ledger"]),
            family={"name": str(section["family"]["name"]), "delta": float(section["family"]["delta"]),
                    "budget": int(section["family"]["budget"])},
            figure_eight=FigureEightRule.from_config(section["figure_eight"]),
            sweep_campaign=section["sweep_campaign"],
            window_s=float(section["window_s"]),
            eta_grid_m=float(section["eta_grid_m"]),
            eta_override=None if override is None else float(override),
            curve={k: float(v) for k, v in curve.items()},
            random_state=int(section["random_state"]),
            guarantee_campaigns=tuple(section["guarantee_campaigns"]),
            confidence=float(section["confidence"]),
            runs_needed=tuple({"epsilon": float(p["epsilon"]), "delta": float(p["delta"])}
                              for p in section["runs_needed"]),
        )

    def psat_params(self) -> dict[str, Any]:
        """The settings of the p_sat fit (:data:`PSAT_KEYS`) as a plain mapping, for rule params."""
        return {"rule": self.rule, "window_s": self.window_s, "eta_grid_m": self.eta_grid_m,
                "eta_override": self.eta_override, "curve": dict(self.curve), "random_state": self.random_state,
                "certified": {"margin_m": float(self.certified["margin_m"]),
                              "tail_quantile": float(self.certified["tail_quantile"])},
                "confidence": self.confidence}

"""Table II metrics per campaign and the long-form Table II (one row per test campaign).

Metrics over all rows of all runs of a campaign: thrust (avg.) = mean ``thrust_kN``; violation =
max(0, h_min − ``height_m``); violation (avg.) = its mean; violation (max.) = its maximum.

The table's method, η, t_c, noise level and features come from the campaign table's own columns
(``controller``, ``eta``, ``t_c``, ``noise_std``) and the network's weights.json — never from names.
The paper's values (:data:`towkite.paper.TABLE2`) are filled in where a row matches one of its eight columns; which
η column (η = 0 or the paper's backoff η = 5) a campaign belongs to is decided by its config spec
(``eta: 0`` or ``eta: backoff``, :func:`paper_eta_kind`), never by the η value in its table, so a backoff
pinned to 0 by ``verification.eta_override`` cannot land in the η = 0 columns. The displayed ``eta`` is
still the table's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from towkite.artifacts import read_parquet_checked
from towkite.integrity import check_sums
from towkite.paper import NOISE_STD, TABLE2, TEXT
from towkite.sim.metrics import campaign_metrics
from towkite.sim.records import check_record, failure_counts, file_sha256

#: Methods of the long-form table: robust NMPC, network (float), network as quantised/embedded.
METHODS = ("rnmpc", "nn", "nnq")
#: Where the closed loop ran.
SOURCES = ("host", "hil")

#: Columns of the long-form Table II, in order.
TABLE2_COLUMNS = [
    "campaign", "method", "source", "features", "eta", "t_c_ms", "noise_std",
    "thrust_avg_kN", "violation_avg_m", "violation_max_m", "runs", "calls", "failed_calls", "fallback_rate",
    "paper_eta", "paper_thrust_avg_kN", "paper_violation_avg_m", "paper_violation_max_m",
]


def method_of(controller: str) -> str:
    """Table II method of a ``controller`` column value: ``rnmpc``, ``nn`` or ``nnq``.

    The value itself or a qualified form ``"<method>:<detail>"`` (e.g. ``"nn:nn_eta0"``) is accepted.
    """
    head = str(controller).split(":", 1)[0].strip().lower()
    if head not in METHODS:
        raise ValueError(f"controller {controller!r} is none of the Table II methods {METHODS}")
    return head


def _single(frame: pd.DataFrame, column: str, campaign: str) -> Any:
    if column not in frame.columns:
        raise ValueError(f"campaign {campaign!r}: table lacks column {column!r} (the campaign table of docs/design.md)")
    values = frame[column].dropna().unique()
    if len(values) != 1:
        raise ValueError(f"campaign {campaign!r}: column {column!r} should hold one value, has {list(values)[:5]}")
    return values[0]


def paper_eta_kind(eta_spec: Any) -> str | None:
    """The paper's η column of a campaign from its config ``eta``: ``"backoff"`` for ``eta: backoff`` (the
    paper's η = 5 column, whatever η the verification chose or ``eta_override`` pinned), ``"zero"`` for a
    numeric 0, ``None`` for anything else (another fixed η, an η draw: no paper column)."""
    if isinstance(eta_spec, str):
        return "backoff" if eta_spec == "backoff" else None
    if isinstance(eta_spec, (int, float)) and not isinstance(eta_spec, bool) and eta_spec == 0:
        return "zero"
    return None


def paper_match(method: str, eta_kind: str | None, t_c_ms: int, noise_std: float) -> dict[str, Any] | None:
    """The paper's Table II column matching these settings, or ``None``.

    ``eta_kind`` is ``"zero"``, ``"backoff"`` (see :func:`paper_eta_kind`) or ``None`` (no paper column).
    """
    if eta_kind not in ("zero", "backoff"):
        return None
    if not math.isclose(noise_std, NOISE_STD, rel_tol=1e-6):
        return None
    for col in TABLE2:
        if col["method"] == method and col["eta"] == eta_kind and col["t_c_ms"] == t_c_ms:
            return col
    return None


@dataclass(frozen=True)
class Table2Row:
    """One campaign for :func:`table2`.

    Attributes
    ----------
    campaign : str
        Campaign name.
    frame : pandas.DataFrame
        Its rows (the campaign table of docs/design.md).
    source : str
        ``"host"`` or ``"hil"``; a ``source`` column in ``frame`` takes precedence.
    features : str or None
        Feature set of the network (``"x3"``/``"x3u"``, from its weights.json); ``None`` for the RNMPC.
    eta_spec : float or str or None
        The campaign's ``eta`` in the config (``0.0``, ``"backoff"``, ...): decides the paper column
        (:func:`paper_eta_kind`); ``None`` (not known) gives no paper column.
    runs : int or None
        The configured run count; the table must have exactly this many runs.
    steps_per_run : int or None
        The configured ``duration / t_e``; every run must have exactly this many rows.
    """

    campaign: str
    frame: pd.DataFrame
    source: str = "host"
    features: str | None = None
    eta_spec: Any = None
    runs: int | None = None
    steps_per_run: int | None = None


def check_run_counts(frame: pd.DataFrame, campaign: str, runs: int | None, steps_per_run: int | None) -> None:
    """Raise ``ValueError`` naming ``campaign`` if its table does not have ``runs`` runs of ``steps_per_run``
    rows each (the config's ``runs`` and ``duration / t_e``); ``None`` skips that check."""
    if "run" not in frame.columns:
        raise ValueError(f"campaign {campaign!r}: table lacks column 'run' (the campaign table of docs/design.md)")
    sizes = frame.groupby("run").size()
    if runs is not None and len(sizes) != int(runs):
        raise ValueError(f"campaign {campaign!r}: table has {len(sizes)} runs, the config says runs = {runs}; "
                         "rebuild the campaign")
    if steps_per_run is not None:
        bad = sizes[sizes != int(steps_per_run)]
        if len(bad):
            listing = ", ".join(f"run {r}: {n}" for r, n in list(bad.items())[:5])
            raise ValueError(f"campaign {campaign!r}: rows per run should be {steps_per_run} (duration / t_e), "
                             f"got {listing}{' …' if len(bad) > 5 else ''}; a truncated run would bias the metrics; "
                             "rebuild the campaign")


def table2_row(spec: Table2Row, h_min: float) -> dict[str, Any]:
    """One long-form Table II row (see :data:`TABLE2_COLUMNS`); violations below ``h_min`` [m]."""
    frame = spec.frame
    check_run_counts(frame, spec.campaign, spec.runs, spec.steps_per_run)
    method = method_of(_single(frame, "controller", spec.campaign))
    eta = float(_single(frame, "eta", spec.campaign))
    t_c_ms = int(round(float(_single(frame, "t_c", spec.campaign)) * 1000.0))
    noise_std = float(_single(frame, "noise_std", spec.campaign))
    source = str(_single(frame, "source", spec.campaign)) if "source" in frame.columns else spec.source
    if source not in SOURCES:
        raise ValueError(f"campaign {spec.campaign!r}: source {source!r} is none of {SOURCES}")
    if method != "rnmpc" and spec.features is None:
        raise ValueError(f"campaign {spec.campaign!r} is a network campaign; give the features of its weights.json")
    row: dict[str, Any] = {
        "campaign": spec.campaign,
        "method": method,
        "source": source,
        "features": spec.features if method != "rnmpc" else "",
        "eta": eta,
        "t_c_ms": t_c_ms,
        "noise_std": noise_std,
        **campaign_metrics(frame, h_min),
    }
    failures = failure_counts(frame)  # each failed call fell back (its status names the fallback)
    row.update(calls=failures["calls"], failed_calls=failures["failed"],
               fallback_rate=failures["failed"] / failures["calls"] if failures["calls"] else 0.0)
    eta_kind = paper_eta_kind(spec.eta_spec)
    row["paper_eta"] = eta_kind or ""
    paper = paper_match(method, eta_kind, t_c_ms, noise_std)
    for key in ("thrust_avg_kN", "violation_avg_m", "violation_max_m"):
        row[f"paper_{key}"] = paper[key] if paper else float("nan")
    return row


def table2(rows_spec: Iterable[Table2Row], h_min: float) -> pd.DataFrame:
    """The long-form Table II: one row per campaign, columns :data:`TABLE2_COLUMNS`; ``h_min`` [m]."""
    rows = [table2_row(spec, h_min) for spec in rows_spec]
    return pd.DataFrame(rows, columns=TABLE2_COLUMNS)


def format_cell(value: Any, column: str) -> str:
    """A Table II value as printed (markdown table, report): ``column`` decides the format (thrust 2
    decimals, violation avg. 3 significant digits in e-notation, violation max. 3 decimals, counts as
    integers); None/NaN/empty as ``–``."""
    if isinstance(value, str):
        return value or "–"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if column in ("runs", "t_c_ms", "calls", "failed_calls"):
        return str(int(value))
    if column.endswith("thrust_avg_kN"):
        return f"{value:.2f}"
    if column.endswith("violation_avg_m"):
        return f"{value:.3e}"
    if column.endswith("violation_max_m"):
        return f"{value:.3f}"
    if column == "fallback_rate":
        return f"{100.0 * value:.2f} %"
    return f"{value:g}"


def table2_markdown(table: pd.DataFrame) -> str:
    """Markdown rendering of :func:`table2`'s output (paper values in the ``paper_*`` columns, – if none)."""
    header = {
        "campaign": "campaign", "method": "method", "source": "source", "features": "features",
        "eta": "η [m]", "t_c_ms": "t_c [ms]", "noise_std": "σ [rad]",
        "thrust_avg_kN": "thrust avg. [kN]", "violation_avg_m": "viol. avg. [m]",
        "violation_max_m": "viol. max. [m]", "runs": "runs", "calls": "controller calls",
        "failed_calls": "failed (fallback)", "fallback_rate": "failed share",
        "paper_eta": "paper η column", "paper_thrust_avg_kN": "paper thrust [kN]",
        "paper_violation_avg_m": "paper viol. avg. [m]", "paper_violation_max_m": "paper viol. max. [m]",
    }
    cols = list(table.columns)
    lines = [
        "| " + " | ".join(header.get(c, c) for c in cols) + " |",
        "|" + "|".join("---" if c in ("campaign", "method", "source", "features") else "---:" for c in cols) + "|",
    ]
    for _, r in table.iterrows():
        lines.append("| " + " | ".join(format_cell(r[c], c) for c in cols) + " |")
    note = (f"\nPaper values: Lucia et al., Table II (σ = {NOISE_STD:g} rad; their backoff column "
            f"η = {TEXT['eta_m']:g} m is matched by the "
            "campaigns with `eta: backoff` in the config, their η = 0 columns by `eta: 0`). "
            "Violation = max(0, h_min − h) over all rows of all runs.\n")
    return "\n".join(lines) + "\n" + note


def table2_from_files(entries: Iterable[Mapping[str, Any]], h_min: float,
                      backoff: float | None = None) -> pd.DataFrame:
    """:func:`table2` from files, each table checked against what the config asks of it.

    Parameters
    ----------
    entries : iterable of mapping
        From :func:`table2_entries`: ``campaign``, ``parquet`` (path), ``spec`` (the campaign's config entry),
        ``source``, ``weights`` (path of the network's weights.json, for its features and its hash, or None),
        ``eta`` (the campaign's config η, for the paper column), ``runs`` and ``steps_per_run`` (checked against
        the table), and optionally ``depends`` (the section hashes the table must record, added by the workflow:
        :mod:`towkite.sim.dependencies`).
    h_min : float
        Minimum height [m].
    backoff : float, optional
        The verified backoff [m] (``psat.json``): every ``eta: backoff`` table must have flown it.

    Raises
    ------
    ValueError
        A table whose record does not match its campaign (see :func:`towkite.sim.records.check_record`).
    """
    from towkite.policy.network import feature_set_name, load_weights

    specs = []
    for entry in entries:
        features = None
        weights = entry.get("weights")
        if weights:  # verified against the SHA256SUMS beside it, when there is one (rule train writes it)
            check_sums(weights, f"retrain it: snakemake --cores 1 --force {weights}")
            features = feature_set_name(load_weights(weights)["features"])
        spec = entry["spec"]
        check_record(entry["parquet"], entry["campaign"], spec,
                     eta_used=backoff if spec["eta"] == "backoff" else None,
                     # on the host the table flew weights.json itself; under HIL, the firmware built from it
                     network_sha256=file_sha256(weights) if weights and spec["source"] == "host" else None,
                     # the config sections it must have been flown with (towkite.sim.dependencies), when given
                     depends=entry.get("depends"))
        frame = read_parquet_checked(Path(entry["parquet"]))
        specs.append(Table2Row(str(entry["campaign"]), frame, str(entry.get("source", "host")), features,
                               eta_spec=entry.get("eta"), runs=entry.get("runs"),
                               steps_per_run=entry.get("steps_per_run")))
    return table2(specs, h_min)


def table2_entries(campaigns: Mapping[str, Mapping[str, Any]], t_e: float,
                   campaign_table: Callable[[str], str], weights_file: Callable[[str], str]) -> list[dict[str, Any]]:
    """The entries of :func:`table2_from_files`: one per test campaign, in config order.

    Only ``role: test`` campaigns are Table II columns (not ``train``, ``sweep``, ``guarantee``, ``validation`` or
    ``certificate``).

    Parameters
    ----------
    campaigns : mapping
        The config's ``campaigns`` section.
    t_e : float
        The estimator step [s] (config ``sim.t_e``): ``steps_per_run`` = ``duration / t_e``.
    campaign_table, weights_file : callable
        The path of a campaign's merged table from its name, and of a network's weights.json from the model's
        name (the workflow's path helpers).

    Returns
    -------
    list of dict
        Each with ``campaign``, ``parquet``, ``spec`` (the config entry), ``source`` (the campaign's ``source``
        key), ``weights`` (of the campaign's ``model``, or ``None``), ``eta`` (the campaign's ``eta`` key: decides
        the paper column), ``runs`` and ``steps_per_run``.
    """
    entries = []
    for name, spec in campaigns.items():
        if spec["role"] != "test":
            continue
        model = spec.get("model")
        entries.append({
            "campaign": name,
            "parquet": campaign_table(name),
            "spec": dict(spec),
            "source": spec["source"],
            "weights": weights_file(model) if model else None,
            "eta": spec["eta"],
            "runs": int(spec["runs"]),
            "steps_per_run": int(round(float(spec["duration"]) / float(t_e))),
        })
    return entries

"""What a campaign table says about itself: the resolved spec it was made with, and its failed controller calls.

Every shard and merged campaign table carries, in its Parquet key-value metadata under :data:`RECORD_KEY`, the
campaign's settings as the job resolved them: the configured spec, the η actually flown (the verified backoff
of an ``eta: backoff`` campaign), and the SHA-256 of the network it flew (``weights.json`` on the host, the
firmware image under HIL). A consumer states what it expects of a table — the campaign's config entry, and
where it knows them the backoff and the network's hash — and :func:`check_record` refuses a table that was made
for something else (a file copied over another, a stale table after a config change).

The record also holds ``depends``: the SHA-256 of each config section the shards were flown with (the campaign's
spec, ``seed``, ``kite``, ``sim``, ``ekf``, ``draws``, and ``nmpc`` or ``firmware`` where they matter) and of the
simulator's version (:mod:`towkite.sim.dependencies`). A consumer that passes the current config's ``depends``
has a table flown with another section refused, naming the section. Only the sections the campaign depends on are
recorded, not a hash of the whole config, so a partial rerun keeps every other table valid.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from towkite.artifacts import read_parquet_metadata
from towkite.sim.control import ESTIMATE_OUT_OF_BOUNDS, OK_STATUSES
from towkite.sim.dependencies import section_label

__all__ = ["RECORD_KEY", "SPEC_FIELDS", "campaign_record", "read_record", "check_record", "check_records",
           "check_dependencies",
           "file_sha256",
           "failure_counts", "check_failure_budget", "FailureBudgetExceeded", "lost_label_rows", "check_label_budget"]

#: Key of the record in a table's Parquet metadata.
RECORD_KEY = "towkite.campaign"
#: The campaign settings a record holds (the keys of a ``campaigns.<name>`` config entry).
SPEC_FIELDS = ("controller", "model", "source", "role", "eta", "t_c", "noise_std", "runs", "duration", "draw_set",
               "label")


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def campaign_record(name: str, spec: Mapping[str, Any], eta_used: float | None,
                    network_sha256: str | None, depends: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The record a campaign table carries.

    Parameters
    ----------
    name : str
        Campaign name.
    spec : mapping
        The campaign's config entry (``campaigns.<name>``).
    eta_used : float or None
        The η every run flew [m], or None when it is drawn per run (the η-sweep).
    network_sha256 : str or None
        SHA-256 of the network's ``weights.json`` (host) or firmware image (HIL); None for the NMPC.
    depends : mapping, optional
        Section → SHA-256 of what the table was flown with
        (:func:`towkite.sim.dependencies.campaign_dependencies`); every table of the pipeline has it.
    """
    record = {"campaign": name, "spec": {k: spec.get(k) for k in SPEC_FIELDS}, "eta_used": eta_used,
              "network_sha256": network_sha256}
    if depends is not None:
        record["depends"] = dict(depends)
    return record


def read_record(path: str | os.PathLike) -> dict[str, Any]:
    """The record of a campaign table.

    Raises
    ------
    ValueError
        The table carries no record (made by something else, or before records existed).
    """
    record = read_parquet_metadata(path, RECORD_KEY)
    if record is None:
        raise ValueError(f"{path} carries no campaign record ({RECORD_KEY!r} metadata): it was not written by "
                         f"rule simulate/merge of this pipeline; rebuild it with `snakemake --force {path}`")
    return record


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=1e-12)
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _rerun(path: str | os.PathLike, record: Mapping[str, Any]) -> str:
    """The command that rebuilds a shard (its record has ``shard``) or a merged table from new shards."""
    if "shard" in record:
        return f"snakemake --cores 1 --force {path}"
    return f"snakemake --cores 2 {path} --forcerun simulate"


def check_dependencies(path: str | os.PathLike, name: str, record: Mapping[str, Any],
                       depends: Mapping[str, str]) -> None:
    """Refuse a table whose recorded ``depends`` differ from ``depends`` (the current config's).

    Raises
    ------
    ValueError
        Naming the file, every differing section (one recorded but not expected, or expected but not recorded,
        differs too) and the command that rebuilds it.
    """
    recorded = record.get("depends")
    if not isinstance(recorded, Mapping):
        raise ValueError(f"{path} records no dependencies (`depends`): it was made before tables recorded what "
                         f"they were flown with; rerun it: {_rerun(path, record)}")
    differing = sorted(k for k in {*recorded, *depends} if recorded.get(k) != depends.get(k))
    if differing:
        sections = ", ".join(section_label(k, name) for k in differing)
        hashes = ", ".join(f"{k}: {str(recorded.get(k))[:12]} recorded, {str(depends.get(k))[:12]} expected"
                           for k in differing)
        raise ValueError(f"{path} was flown with another {sections} than this config's (sha256 {hashes}); "
                         f"rerun it: {_rerun(path, record)}")


def check_record(path: str | os.PathLike, name: str, spec: Mapping[str, Any], *, eta_used: float | None = None,
                 network_sha256: str | None = None, depends: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Refuse a campaign table whose record does not match what the config asks of it.

    Parameters
    ----------
    path : path
        The table.
    name : str
        The campaign it should be.
    spec : mapping
        The campaign's config entry.
    eta_used : float, optional
        The backoff the table should have flown [m] (for ``eta: backoff`` campaigns, when known).
    network_sha256 : str, optional
        The hash of the network it should have flown, when known.
    depends : mapping, optional
        The current config's section hashes for the campaign (:func:`towkite.sim.dependencies.campaign_dependencies`,
        given to the rule as a parameter): a table flown with another section is refused
        (:func:`check_dependencies`).

    Returns
    -------
    dict
        The record.

    Raises
    ------
    ValueError
        Naming the file, each setting that differs (recorded against expected) and the fix.
    """
    record = read_record(path)
    problems = []
    if record.get("campaign") != name:
        problems.append(f"campaign: recorded {record.get('campaign')!r}, expected {name!r}")
    recorded = record.get("spec") or {}
    for key in SPEC_FIELDS:
        if not _same(recorded.get(key), spec.get(key)):
            problems.append(f"{key}: recorded {recorded.get(key)!r}, the config says {spec.get(key)!r}")
    if eta_used is not None and not _same(record.get("eta_used"), float(eta_used)):
        problems.append(f"eta flown: recorded {record.get('eta_used')!r} m, the verified backoff is {eta_used!r} m")
    if network_sha256 is not None and record.get("network_sha256") != network_sha256:
        problems.append(f"network: recorded sha256 {str(record.get('network_sha256'))[:12]}…, "
                        f"the current one is {network_sha256[:12]}…")
    if problems:
        raise ValueError(f"{path} is not the table campaign {name!r} asks for:\n  - " + "\n  - ".join(problems)
                         + f"\nrebuild it from new shards with `snakemake {path} --forcerun simulate` (a table copied "
                         "over another, or made before the config, the backoff or the network changed)")
    if depends is not None:
        check_dependencies(path, name, record, depends)
    return record


def check_records(inputs: Mapping[str, str], tables: Mapping[str, Mapping[str, Any]]) -> None:
    """:func:`check_record` for every named input that is a campaign table.

    Parameters
    ----------
    inputs : mapping
        Input name → path (a rule's named inputs).
    tables : mapping
        Input name → ``{"campaign": name, "spec": config entry, "depends": section hashes}`` for the inputs that
        are campaign tables (``depends`` optional); names that are not inputs are skipped.
    """
    for name, table in tables.items():
        if name in inputs:
            check_record(inputs[name], table["campaign"], table["spec"], depends=table.get("depends"))


def failure_counts(frame: pd.DataFrame, column: str = "status") -> dict[str, int]:
    """Controller calls of a campaign table by outcome: ``calls``, ``failed``, and ``by_status`` for each status.

    A failed call is one whose status is not in :data:`towkite.sim.control.OK_STATUSES`; its fallback is named in
    the status (``"<failure>|fallback:<what>"``). ``column`` is ``status`` (the controller that flew) or
    ``label_status`` (the labelling NMPC of a labelled campaign).
    """
    status = frame.loc[frame["ctrl"].to_numpy(dtype=bool), column].astype(str)
    counts = status.value_counts().sort_index()
    failed = int((~status.isin(OK_STATUSES)).sum())
    return {"calls": int(status.size), "failed": failed, "by_status": {str(k): int(v) for k, v in counts.items()}}


class FailureBudgetExceeded(ValueError):
    """A campaign whose controller failed (and fell back) more often than the configured budget allows."""


def check_failure_budget(frame: pd.DataFrame, name: str, max_rate: float, max_count: int,
                         column: str = "status") -> dict[str, Any]:
    """Fail a campaign whose failed calls (in ``column``, see :func:`failure_counts`) exceed both ``max_rate`` (a
    fraction) and ``max_count``.

    Both must be exceeded, so that a single fallback in a 40-call smoke campaign (2.5 %) does not fail it, and a
    handful in a large campaign does not either.

    Returns
    -------
    dict
        :func:`failure_counts` plus ``rate``.

    Raises
    ------
    FailureBudgetExceeded
        Naming the campaign, the counts by status and the config keys of the budget.
    """
    counts = failure_counts(frame, column)
    rate = counts["failed"] / counts["calls"] if counts["calls"] else 0.0
    counts["rate"] = float(rate)
    if counts["failed"] > max_count and rate > max_rate:
        by = ", ".join(f"{k or '<none>'}: {v}" for k, v in counts["by_status"].items())
        raise FailureBudgetExceeded(
            f"campaign {name!r}: {counts['failed']} of {counts['calls']} "
            f"{'controller calls' if column == 'status' else 'labelling NMPC solves'} failed "
            f"({100 * rate:.2f} %), over the budget of failure_budget.max_rate = {max_rate:g} and "
            f"failure_budget.max_count = {max_count}; calls by status: {by}. Each failure is recorded with its "
            "fallback in the status column: look at the shard logs, fix the controller, or raise the budget")
    return counts


def lost_label_rows(frame: pd.DataFrame, window_s: float) -> pd.Series:
    """Rows of a labelled campaign table that lie outside its label budget: those of lost runs near their loss.

    A run is lost when the network took the kite out of the labelling NMPC's state box: a controller row's
    ``label_status`` is :data:`towkite.sim.control.ESTIMATE_OUT_OF_BOUNDS`. From then on the NMPC is handed no
    estimate it could solve, and in the seconds before it it is asked to save a kite that cannot be saved. Its rows
    from ``window_s`` [s] before its first such row on are marked.

    Returns
    -------
    pandas.Series
        Boolean, aligned with ``frame``: True for the marked rows.
    """
    ctrl = frame["ctrl"].to_numpy(dtype=bool)
    out = frame["label_status"].astype(str).str.startswith(ESTIMATE_OUT_OF_BOUNDS).to_numpy() & ctrl
    exit_t = frame.loc[out].groupby("run")["t"].min()
    start = frame["run"].map(exit_t - window_s)  # NaN for a run that was not lost: never marked
    return frame["t"] >= start


def check_label_budget(frame: pd.DataFrame, name: str, max_rate: float, max_count: int,
                       lost_window_s: float) -> dict[str, Any]:
    """:func:`check_failure_budget` of a labelled campaign's NMPC labels, its lost runs near their loss left out.

    The labels of :func:`lost_label_rows` stay in the table (their failed ones are not trained on, as every failed
    label); they are counted apart under ``lost``. A labeller that fails where the kite can still be flown fails
    the budget as before.

    Returns
    -------
    dict
        :func:`check_failure_budget`'s counts of the labels within the budget, plus ``lost``: ``runs``, ``window_s``
        and the :func:`failure_counts` of the labels left out.

    Raises
    ------
    FailureBudgetExceeded
        As :func:`check_failure_budget`, for the labels within the budget.
    """
    lost = lost_label_rows(frame, lost_window_s).to_numpy()
    counts = check_failure_budget(frame.loc[~lost], name, max_rate, max_count, "label_status")
    counts["lost"] = {"runs": int(frame.loc[lost, "run"].nunique()), "window_s": float(lost_window_s),
                      **failure_counts(frame.loc[lost], "label_status")}
    return counts

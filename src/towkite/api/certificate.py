"""The certificates of ``results/verification/guarantee.json`` as a small typed view: :func:`read_certificate`.

A certificate (``towkite.verify.certificates``) bounds P(γ_h = +1), the probability that a run keeps h ≥ h_min
throughout, from below at a confidence, on runs whose draws informed nothing. The view types the fields every
version of the file has and passes the others through as they are (:attr:`Certificate.extra`: the ledger's
``registered``, ``ledger_row``, ``delta``, ``family_confidence`` and whatever a later version adds).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from towkite.integrity import JSON_CHECKSUM_FIELD, check_json

#: The file the guarantee rule writes, inside ``results/verification/``.
GUARANTEE_FILE = "guarantee.json"
#: How to make the file, for the error messages.
MAKE_IT = "snakemake --cores 2 results/verification/guarantee.json"
#: The fields :class:`Certificate` types; every other field goes to :attr:`Certificate.extra`.
TYPED_FIELDS = ("name", "p_sat_lower", "target", "confidence", "passed", "runs", "satisfied", "network_sha256")


@dataclass(frozen=True)
class Certificate:
    """One certificate of ``guarantee.json``.

    Attributes
    ----------
    name : str
        Its name (a key of the config's ``verification.certificates``, e.g. ``host``, ``hil``).
    p_sat_lower : float
        Lower confidence bound on p_sat = P(γ_h = +1) [-], in [0, 1].
    target : float
        The bound it must reach to pass [-], in (0, 1).
    confidence : float
        The confidence of the bound, 1 − δ [-].
    passed : bool
        ``p_sat_lower >= target``.
    runs : int
        Runs flown (Bernoulli trials).
    satisfied : int
        Runs with h ≥ h_min throughout.
    network_sha256 : str or None
        SHA-256 of the weights.json of the network it flew (compare :attr:`towkite.api.Controller.sha256`).
    extra : mapping
        Every other field of the entry, read-only, as the file has it.
    path : pathlib.Path
        The file it was read from.
    """

    name: str
    p_sat_lower: float
    target: float
    confidence: float
    passed: bool
    runs: int
    satisfied: int
    network_sha256: str | None
    extra: MappingProxyType = field(repr=False)
    path: Path = field(repr=False)

    @property
    def violated(self) -> int:
        """Runs that went below h_min."""
        return self.runs - self.satisfied

    def __getitem__(self, key: str) -> Any:
        """Any field of the entry by its name in the file, typed or passed through."""
        if key in TYPED_FIELDS:
            return getattr(self, key)
        try:
            return self.extra[key]
        except KeyError:
            raise KeyError(f"certificate {self.name!r} of {self.path} has no field {key!r}; it has "
                           f"{', '.join([*TYPED_FIELDS, *self.extra])}") from None


def _guarantee_file(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        path = path / GUARANTEE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; make it: {MAKE_IT}")
    return path


def _entry(entry: Any, index: int, path: Path) -> Certificate:
    def bad(what: str) -> ValueError:
        return ValueError(f"{path}: certificate {index} {what}; it was written by another version of rule "
                          f"guarantee: rebuild it: {MAKE_IT} --forcerun guarantee")

    if not isinstance(entry, dict):
        raise bad(f"is a {type(entry).__name__}, not an object")
    missing = [key for key in TYPED_FIELDS if key not in entry]
    if missing:
        raise bad(f"({entry.get('name', '?')!r}) has no {', '.join(missing)}")

    def number(key: str, low: float = 0.0, high: float = 1.0) -> float:
        value = entry[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (low <= value <= high):
            raise bad(f"({entry['name']!r}): {key} = {value!r} is not a number in [{low:g}, {high:g}]")
        return float(value)

    def count(key: str) -> int:
        value = entry[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise bad(f"({entry['name']!r}): {key} = {value!r} is not a count")
        return value

    if not isinstance(entry["name"], str) or not isinstance(entry["passed"], bool):
        raise bad(f"({entry['name']!r}): name must be a string and passed a boolean")
    if not (entry["network_sha256"] is None or isinstance(entry["network_sha256"], str)):
        raise bad(f"({entry['name']!r}): network_sha256 = {entry['network_sha256']!r} is not a hash")
    runs, satisfied = count("runs"), count("satisfied")
    if satisfied > runs:
        raise bad(f"({entry['name']!r}): {satisfied} satisfied of {runs} runs")
    return Certificate(name=entry["name"], p_sat_lower=number("p_sat_lower"), target=number("target"),
                       confidence=number("confidence"), passed=entry["passed"], runs=runs, satisfied=satisfied,
                       network_sha256=entry["network_sha256"],
                       extra=MappingProxyType({k: v for k, v in entry.items() if k not in TYPED_FIELDS}), path=path)


def read_certificates(path: str | Path) -> dict[str, Certificate]:
    """Every certificate of a ``guarantee.json``, by name, in the file's order.

    Parameters
    ----------
    path : str or pathlib.Path
        ``results/verification/guarantee.json``, or the directory that holds it.

    Raises
    ------
    FileNotFoundError
        If the file does not exist (the message gives the command that makes it).
    ValueError
        If it is not JSON, has no certificates, or a certificate lacks a typed field or has one out of range.
    towkite.integrity.ChecksumError
        If its content does not match its ``"sha256"`` field (a file written before the checksums has none, and
        is read as it is).
    """
    path = _guarantee_file(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err}); rebuild it: {MAKE_IT} --forcerun guarantee") from None
    if isinstance(data, dict) and JSON_CHECKSUM_FIELD in data:  # sealed (every file since the checksums): verified
        data = check_json(data, path, f"rebuild it: {MAKE_IT} --forcerun guarantee")
    entries = data.get("certificates") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise ValueError(f"{path} has no certificates; the guarantee rule writes them when the config lists "
                         f"verification.certificates: {MAKE_IT}")
    certificates = [_entry(entry, i, path) for i, entry in enumerate(entries)]
    return {c.name: c for c in certificates}


def read_certificate(path: str | Path, name: str | None = None) -> Certificate:
    """One certificate of a ``guarantee.json``.

    Parameters
    ----------
    path : str or pathlib.Path
        ``results/verification/guarantee.json``, or the directory that holds it.
    name : str, optional
        The certificate (``host``, ``hil``: the config's ``verification.certificates``); may be left out when
        the file has only one.

    Returns
    -------
    Certificate
        Its typed fields, the others in :attr:`Certificate.extra`.

    Raises
    ------
    KeyError
        If there is no certificate ``name``, or ``name`` is left out and the file has several (the message lists them).
    """
    certificates = read_certificates(path)
    if name is None:
        if len(certificates) == 1:
            return next(iter(certificates.values()))
        raise KeyError(f"{_guarantee_file(path)} has the certificates {', '.join(certificates) or 'none'}; "
                       "name the one to read: read_certificate(path, name)")
    if name not in certificates:
        raise KeyError(f"{_guarantee_file(path)} has no certificate {name!r}; it has "
                       f"{', '.join(certificates) or 'none'} (config verification.certificates)")
    return certificates[name]

"""The certificate ledger: every certificate statement, registered before it flies, its result, and spent draws.

The ledger is a CSV file kept in the repository and written by people, never by the pipeline. It is append-only:
every earlier version of the file is a prefix of today's (:func:`check_append_only`, which a test runs over the
file's git history). One row per event, numbered from 1 in the ``row`` column:

``registration``
    A certificate statement, committed before it flies: what flies (the SHA-256 of the network's ``weights.json``
    and, for a firmware certificate, of the image), ``t_c`` [s], ``noise_std`` [rad], ``duration_s`` [s], the
    draw set, ``runs``, the ``claim`` (the event each run is a trial of, :data:`CLAIMS`), its ``target``
    probability, its ``delta`` (1 − confidence) and the ``family`` whose family-wise confidence it draws on.
``result``
    The flight of the registration of the same ``statement``: ``violated`` runs, the ``p_sat_lower`` bound,
    ``passed``. At most one per registration, after it.
``spent``
    A draw set that informed a design choice without a certificate: no certificate may fly it.

A run is a Bernoulli trial of the statement's claim:

``""`` (empty)
    γ_h = +1: h ≥ h_min at every step of the run (the satisfaction p_sat; every row before the column existed).
``floor:<m>``
    min_t h ≥ h_min − m [m]: a severity statement (its complement bounds how deep a violation goes).
``thrust:<r>``
    the run's mean thrust ≥ r × the robust NMPC's mean thrust on the same draws (a performance statement, on the
    first ``runs`` runs of the certificate's draws, which the RNMPC flies too).

Columns are only appended, like rows: a row written before a column existed stops before it and reads it as empty
(:data:`APPENDED_FIELDS`), and a version of the file may extend its predecessor's header by such columns.

Draw sets are identified by what seeds them, their key (:func:`towkite.sim.draws.draw_set_key`), not by their
names: each row states the key of its draw set, and a ledger in which two names share a key is refused.

A family holds with confidence at least 1 − Σ δ over its registered statements, failed ones included
(Bonferroni's inequality, valid under any dependence): :meth:`Ledger.family_confidence`.
"""

from __future__ import annotations

import csv
import io
import math
import re
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from towkite.sim.draws import draw_set_key
from towkite.verify.guarantee import clopper_pearson_lower

#: The ledger's columns, in order (its header line).
FIELDS = ("row", "date", "event", "statement", "family", "commit", "source", "controller", "network_sha256",
          "image_sha256", "t_c", "noise_std", "duration_s", "draw_set", "draw_key", "runs", "target", "delta",
          "violated", "p_sat_lower", "passed", "note", "claim")
#: Columns appended after the ledger's first rows, in order: an earlier row may stop before them (read as empty).
APPENDED_FIELDS = ("claim",)
#: The kinds of row.
EVENTS = ("registration", "result", "spent")
#: What a registration states about the flight, beside the draw set: the fields a certificate must match.
STATEMENT_FIELDS = ("source", "controller", "t_c", "noise_std", "duration_s", "runs", "claim", "target")
#: What flies a certificate: the Python network on the host, the firmware image under QEMU, or its C natively.
SOURCES = ("host", "hil", "native")
#: The claim kinds beside the satisfaction claim ``""``: their prefixes and the range of their number.
CLAIMS = {"floor": (0.0, 100.0), "thrust": (0.0, 2.0)}
#: How far a recorded p_sat bound may lie from the one its counts give (the records kept four decimals).
P_SAT_TOLERANCE = 5e-5
_SHA256 = re.compile(r"[0-9a-f]{64}")
_DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


@dataclass(frozen=True)
class LedgerRow:
    """One event of the ledger; fields a kind of row does not use are empty (``""`` or None)."""

    row: int
    date: str
    event: str
    statement: str
    family: str
    commit: str
    source: str
    controller: str
    network_sha256: str
    image_sha256: str
    t_c: float | None
    noise_std: float | None
    duration_s: float | None
    draw_set: str
    draw_key: int
    runs: int | None
    target: float | None
    delta: float | None
    violated: int | None
    p_sat_lower: float | None
    passed: bool | None
    note: str
    claim: str = ""

    def statement_values(self) -> dict[str, object]:
        """The :data:`STATEMENT_FIELDS` of a registration."""
        return {key: getattr(self, key) for key in STATEMENT_FIELDS}


class Ledger:
    """A parsed, checked ledger (:func:`read_ledger`).

    Attributes
    ----------
    path : str
        Where it was read from (for messages).
    rows : tuple of LedgerRow
        Its rows, in order.
    """

    def __init__(self, rows: Sequence[LedgerRow], path: str = "<ledger>") -> None:
        self.path = path
        self.rows = tuple(rows)
        _check_rows(self.rows, path)

    def registrations(self) -> list[LedgerRow]:
        """The registration rows, in order."""
        return [r for r in self.rows if r.event == "registration"]

    def result_of(self, registration: LedgerRow) -> LedgerRow | None:
        """The result row of a registration, or None while it has not flown."""
        return next((r for r in self.rows if r.event == "result" and r.statement == registration.statement), None)

    def spent(self) -> list[LedgerRow]:
        """The spent rows, in order."""
        return [r for r in self.rows if r.event == "spent"]

    def by_key(self, key: int) -> list[LedgerRow]:
        """Every row whose draw set has seeding key ``key``."""
        return [r for r in self.rows if r.draw_key == key]

    def names_by_key(self) -> dict[int, set[str]]:
        """Seeding key → the draw-set names the ledger spells it with."""
        out: dict[int, set[str]] = {}
        for r in self.rows:
            if r.draw_set:
                out.setdefault(r.draw_key, set()).add(r.draw_set)
        return out

    def family_statements(self, family: str) -> list[LedgerRow]:
        """The registrations of ``family``, failed and unflown ones included."""
        return [r for r in self.registrations() if r.family == family]

    def family_confidence(self, families: Iterable[str]) -> float:
        """1 − Σ δ over the registrations of ``families``: a lower bound on the confidence that all their
        statements hold together (Bonferroni), floored at 0."""
        wanted = set(families)
        total = math.fsum(float(r.delta) for r in self.registrations() if r.family in wanted)
        return max(0.0, 1.0 - total)

    def families(self) -> list[str]:
        """The families of the registrations, in order of first appearance."""
        return list(dict.fromkeys(r.family for r in self.registrations()))


def family_confidence(deltas: Iterable[float]) -> float:
    """The family-wise confidence of statements with risks ``deltas``: 1 − Σ δ, floored at 0 (Bonferroni)."""
    return max(0.0, 1.0 - math.fsum(float(d) for d in deltas))


# ------------------------------------------------------------------------------------------------- reading
def read_ledger(path: str | Path) -> Ledger:
    """Read and check a ledger file.

    Raises
    ------
    FileNotFoundError
        The file is missing (naming ``verification.ledger``).
    ValueError
        A malformed header or row, naming the row and the fix.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"certificate ledger {path} not found; verification.ledger names the ledger file "
                                "(the repository's is verification/ledger.csv), create it with the header "
                                f"{','.join(FIELDS)}")
    return parse_ledger(path.read_text(encoding="utf-8"), str(path))


def parse_ledger(text: str, path: str = "<ledger>") -> Ledger:
    """Parse a ledger from its text (see :func:`read_ledger`)."""
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise ValueError(f"{path}: empty; the first line must be the header {','.join(FIELDS)}") from None
    shortest = len(FIELDS) - len(APPENDED_FIELDS)
    if not (shortest <= len(header) <= len(FIELDS) and tuple(header) == FIELDS[:len(header)]):
        raise ValueError(f"{path}: header {','.join(header)!r} is not {','.join(FIELDS)!r} (its last "
                         f"{len(APPENDED_FIELDS)} columns, appended later, may be missing)")
    rows = []
    for line_no, values in enumerate(reader, start=2):
        if not values:
            continue
        if not shortest <= len(values) <= len(FIELDS):
            raise ValueError(f"{path}, line {line_no}: {len(values)} fields, the header has {len(FIELDS)} (a row "
                             f"written before the columns {', '.join(APPENDED_FIELDS)} existed has {shortest})")
        values = values + [""] * (len(FIELDS) - len(values))
        rows.append(_row(dict(zip(FIELDS, values)), f"{path}, line {line_no}"))
    return Ledger(rows, path)


def _row(values: dict[str, str], where: str) -> LedgerRow:
    def number(key, kind=float):
        text = values[key].strip()
        if text == "":
            return None
        try:
            return kind(text)
        except ValueError:
            raise ValueError(f"{where}: {key} = {text!r} is not a{'n integer' if kind is int else ' number'}") from None

    passed = values["passed"].strip()
    if passed not in ("", "true", "false"):
        raise ValueError(f"{where}: passed = {passed!r} must be true, false or empty")
    row = number("row", int)
    key = number("draw_key", int)
    if row is None or key is None:
        raise ValueError(f"{where}: row and draw_key are required")
    return LedgerRow(
        row=row, date=values["date"].strip(), event=values["event"].strip(), statement=values["statement"].strip(),
        family=values["family"].strip(), commit=values["commit"].strip(), source=values["source"].strip(),
        controller=values["controller"].strip(), network_sha256=values["network_sha256"].strip(),
        image_sha256=values["image_sha256"].strip(), t_c=number("t_c"), noise_std=number("noise_std"),
        duration_s=number("duration_s"), draw_set=values["draw_set"].strip(), draw_key=key, runs=number("runs", int),
        target=number("target"), delta=number("delta"), violated=number("violated", int),
        p_sat_lower=number("p_sat_lower"), passed=None if passed == "" else passed == "true",
        note=values["note"].strip(), claim=values["claim"].strip(),
    )


def _check_rows(rows: Sequence[LedgerRow], path: str) -> None:
    problems = []
    registered: dict[str, LedgerRow] = {}
    results: set[str] = set()
    names: dict[int, str] = {}
    last_date = ""
    for i, r in enumerate(rows, start=1):
        at = f"row {r.row}"
        if r.row != i:
            problems.append(f"{at}: rows are numbered 1, 2, … in order; expected {i}")
        if not _DATE.fullmatch(r.date):
            problems.append(f"{at}: date {r.date!r} is not YYYY-MM-DD")
        elif r.date < last_date:
            problems.append(f"{at}: date {r.date} is before the previous row's {last_date} (the ledger is in order)")
        last_date = max(last_date, r.date)
        if r.event not in EVENTS:
            problems.append(f"{at}: event {r.event!r} is not one of {EVENTS}")
            continue
        if not r.draw_set:
            problems.append(f"{at}: no draw_set")
        elif r.draw_key != draw_set_key(r.draw_set):
            problems.append(f"{at}: draw_key {r.draw_key} is not the seeding key of {r.draw_set!r} "
                            f"({draw_set_key(r.draw_set)}, towkite.sim.draws.draw_set_key)")
        elif names.setdefault(r.draw_key, r.draw_set) != r.draw_set:
            problems.append(f"{at}: draw sets {names[r.draw_key]!r} and {r.draw_set!r} share the seeding key "
                            f"{r.draw_key}: they are the same draws under two names")
        if r.event == "registration":
            problems += [f"{at}: {p}" for p in _registration_problems(r)]
            if r.statement in registered:
                problems.append(f"{at}: statement {r.statement!r} is already registered in row "
                                f"{registered[r.statement].row}")
            registered.setdefault(r.statement, r)
        elif r.event == "result":
            reg = registered.get(r.statement)
            if reg is None:
                problems.append(f"{at}: result of statement {r.statement!r}, which no earlier row registers")
            elif r.statement in results:
                problems.append(f"{at}: statement {r.statement!r} has a result already (a statement flies once)")
            else:
                problems += [f"{at}: {p}" for p in _result_problems(r, reg)]
            results.add(r.statement)
        elif not r.note:
            problems.append(f"{at}: a spent row says in its note which choice the draws informed")
    if problems:
        raise ValueError(f"certificate ledger {path} is not valid:\n  - " + "\n  - ".join(problems)
                         + "\nthe ledger is append-only: correct a mistake with a new row, not by editing one")


def _registration_problems(r: LedgerRow) -> list[str]:
    problems = []
    if not r.statement or not r.family:
        problems.append("a registration names its statement and family")
    if r.source not in SOURCES or r.controller not in ("nn", "nnq"):
        problems.append(f"source {r.source!r} / controller {r.controller!r} must be one of {', '.join(SOURCES)} / "
                        "nn or nnq")
    claim = claim_problem(r.claim)
    if claim:
        problems.append(claim)
    for key in ("network_sha256", "image_sha256"):
        value = getattr(r, key)
        if value and not _SHA256.fullmatch(value):
            problems.append(f"{key} {value!r} is not a lowercase hex SHA-256")
    missing = [k for k in ("t_c", "noise_std", "duration_s", "runs", "target", "delta") if getattr(r, k) is None]
    if missing:
        problems.append(f"a registration states {', '.join(missing)}")
    else:
        if not (0.0 < r.target < 1.0 and 0.0 < r.delta < 1.0):
            problems.append(f"target {r.target} and delta {r.delta} must lie in (0, 1)")
        if r.runs < 1:
            problems.append(f"runs {r.runs} must be >= 1")
    if any(getattr(r, k) is not None for k in ("violated", "p_sat_lower", "passed")):
        problems.append("a registration has no result fields (the result is a row of its own)")
    return problems


def parse_claim(claim: str) -> tuple[str, float]:
    """A claim's kind (``""``, ``floor``, ``thrust``) and number (0 for ``""``), checked against :data:`CLAIMS`.

    Raises
    ------
    ValueError
        Naming the claim and what is wrong with it.
    """
    if claim == "":
        return "", 0.0
    kind, _, number = claim.partition(":")
    if kind not in CLAIMS:
        raise ValueError(f"claim {claim!r} is not one of '' (h >= h_min), "
                         + ", ".join(f"'{k}:<number>'" for k in CLAIMS))
    low, high = CLAIMS[kind]
    try:
        value = float(number)
    except ValueError:
        raise ValueError(f"claim {claim!r}: {number!r} is not a number") from None
    if not (math.isfinite(value) and low < value <= high):
        raise ValueError(f"claim {claim!r}: {value} must lie in ({low:g}, {high:g}]")
    return kind, value


def claim_problem(claim: str) -> str | None:
    """What is wrong with a claim's text (:func:`parse_claim`), or None for a valid one."""
    try:
        parse_claim(claim)
    except ValueError as exc:
        return str(exc)
    return None


def describe_claim(claim: str) -> str:
    """A claim in words, for reports: ``h ≥ h_min``, ``h ≥ h_min − 1 m``, ``thrust ≥ 0.97 × RNMPC's``."""
    kind, value = parse_claim(claim)
    if kind == "floor":
        return f"h ≥ h_min − {value:g} m"
    if kind == "thrust":
        return f"thrust ≥ {value:g} × RNMPC's"
    return "h ≥ h_min"


def _result_problems(r: LedgerRow, reg: LedgerRow) -> list[str]:
    if r.draw_key != reg.draw_key:
        return [f"result on draw set {r.draw_set!r}, registration row {reg.row} on {reg.draw_set!r}"]
    if r.violated is None or r.p_sat_lower is None or r.passed is None:
        return ["a result states violated, p_sat_lower and passed"]
    if not 0 <= r.violated <= reg.runs:
        return [f"violated {r.violated} is not between 0 and the registered {reg.runs} runs"]
    lower = clopper_pearson_lower(reg.runs - r.violated, reg.runs, 1.0 - reg.delta)
    problems = []
    if abs(lower - r.p_sat_lower) > P_SAT_TOLERANCE:
        problems.append(f"p_sat_lower {r.p_sat_lower} is not the Clopper–Pearson bound of {reg.runs - r.violated} of "
                        f"{reg.runs} at δ = {reg.delta} ({lower:.5f})")
    if r.passed != (lower >= reg.target):
        problems.append(f"passed = {str(r.passed).lower()}, but the bound {lower:.5f} against the target "
                        f"{reg.target} says {str(lower >= reg.target).lower()}")
    return problems


# ---------------------------------------------------------------------------------------------- append-only
def check_append_only(versions: Sequence[str], path: str = "the ledger") -> None:
    """Every version of the ledger is a prefix of the next, line by line (rows are only ever appended).

    Parameters
    ----------
    versions : sequence of str
        The file's texts, oldest first (today's last).

    Raises
    ------
    ValueError
        Naming the first version that is not a prefix of its successor and the first line that differs.
    """
    for i in range(1, len(versions)):
        before, after = versions[i - 1].splitlines(), versions[i].splitlines()
        if before and after and _header_extends(before[0], after[0]):
            before, after = before[1:], after[1:]
        if after[:len(before)] == before:
            continue
        line = next((j for j, (a, b) in enumerate(zip(before, after)) if a != b), min(len(before), len(after)))
        was = before[line] if line < len(before) else "(nothing)"
        now = after[line] if line < len(after) else "(nothing: the row was dropped)"
        line += len(versions[i - 1].splitlines()) - len(before)
        raise ValueError(f"{path}: version {i + 1} of {len(versions)} does not extend version {i}: line {line + 1} "
                         f"was {was!r}, is {now!r}; the ledger is append-only (add a row instead)")


def _header_extends(before: str, after: str) -> bool:
    """Whether header ``after`` is ``before`` with columns of :data:`APPENDED_FIELDS` appended (or the same)."""
    old, new = before.split(","), after.split(",")
    return new[:len(old)] == old and all(column in APPENDED_FIELDS for column in new[len(old):])


def git_versions(path: str | Path, repo: str | Path) -> list[str]:
    """The committed versions of ``path`` in the git checkout ``repo``, oldest first, then the working tree's.

    Raises
    ------
    RuntimeError
        ``repo`` is not a git checkout or git failed (naming the command).
    """
    rel = str(path)

    def git(*args: str) -> str:
        proc = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"git {' '.join(args)} failed in {repo}: {proc.stderr.strip()}")
        return proc.stdout

    commits = git("log", "--format=%H", "--reverse", "--", rel).split()
    versions = [git("show", f"{c}:{rel}") for c in commits if _exists(git, c, rel)]
    current = Path(repo) / rel
    if current.is_file():
        versions.append(current.read_text(encoding="utf-8"))
    return versions


def _exists(git, commit: str, rel: str) -> bool:
    return bool(git("ls-tree", "--name-only", commit, "--", rel).strip())

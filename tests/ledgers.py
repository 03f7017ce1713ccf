"""Ledger rows for tests: the text of small ledgers built row by row (towkite.verify.ledger's format)."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping

from towkite.sim.draws import draw_set_key
from towkite.verify.guarantee import clopper_pearson_lower
from towkite.verify.ledger import FIELDS

SHA_A = "a" * 64
SHA_B = "b" * 64


def ledger_text(rows: Iterable[Mapping[str, object]]) -> str:
    """A ledger file's text: the header, then ``rows`` (missing fields empty)."""
    out = io.StringIO()
    writer = csv.DictWriter(out, FIELDS, lineterminator="\n", restval="")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def spent_row(row: int, draw_set: str, date: str = "2026-12-25") -> dict[str, object]:
    return {"row": row, "date": date, "event": "spent", "draw_set": draw_set, "draw_key": draw_set_key(draw_set),
            "note": "informed a choice"}


def registration_row(row: int, statement: str, draw_set: str, *, family: str = "family-1", source: str = "host",
                     network: str = SHA_A, image: str = "", runs: int = 1000, duration_s: float = 0.25,
                     target: float = 0.99, delta: float = 0.0025, date: str = "2026-12-25",
                     claim: str = "") -> dict[str, object]:
    return {"row": row, "date": date, "event": "registration", "statement": statement, "family": family,
            "commit": "abcdef0", "source": source, "controller": "nn", "network_sha256": network,
            "image_sha256": image, "t_c": 0.15, "noise_std": 0.01, "duration_s": duration_s, "draw_set": draw_set,
            "draw_key": draw_set_key(draw_set), "runs": runs, "target": target, "delta": delta, "claim": claim}


def result_row(row: int, registration: Mapping[str, object], violated: int,
               date: str = "2026-12-25") -> dict[str, object]:
    runs, delta = int(registration["runs"]), float(registration["delta"])
    lower = clopper_pearson_lower(runs - violated, runs, 1.0 - delta)
    return {"row": row, "date": date, "event": "result", "statement": registration["statement"],
            "family": registration["family"], "draw_set": registration["draw_set"],
            "draw_key": registration["draw_key"], "violated": violated, "p_sat_lower": f"{lower:.6f}",
            "passed": str(lower >= float(registration["target"])).lower()}

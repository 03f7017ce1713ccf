"""Numbers as the report prints them: at the precision they carry, as plain strings.

Every formatter returns ``–`` for a missing value (``None`` or NaN). Small and large numbers are written with
a power of ten (``1.1 × 10⁻⁶``), never in e-notation, so the strings read as in a paper.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["MISSING", "count", "fixed", "is_missing", "paper_value", "percent", "plain", "sig", "signed_percent"]

#: The string of a missing value.
MISSING = "–"

_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def is_missing(value: Any) -> bool:
    """True for ``None``, NaN and the empty string."""
    if value is None or (isinstance(value, str) and not value):
        return True
    return isinstance(value, float) and math.isnan(value)


def _power_of_ten(mantissa: str, exponent: int) -> str:
    return f"{mantissa} × 10{str(exponent).translate(_SUPERSCRIPT)}"


def sig(value: Any, digits: int, small: float = 1e-3, large: float = 1e6) -> str:
    """``value`` with ``digits`` significant digits (trailing zeros kept: they are significant).

    Values with magnitude below ``small`` or from ``large`` on are written with a power of ten; zero is ``0``.

    Examples
    --------
    >>> sig(15.188, 3), sig(0.7766, 3), sig(1.126e-6, 2), sig(0.0010012, 2), sig(0.0, 2)
    ('15.2', '0.777', '1.1 × 10⁻⁶', '0.0010', '0')
    """
    if is_missing(value):
        return MISSING
    v = float(value)
    if v == 0:
        return "0"
    if not math.isfinite(v):
        return str(v)
    mantissa, exp = f"{v:.{digits - 1}e}".split("e")
    exponent = int(exp)
    if abs(v) < small or abs(v) >= large:
        return _power_of_ten(mantissa, exponent)
    decimals = max(digits - 1 - exponent, 0)
    return f"{round(v, decimals):.{decimals}f}"


def fixed(value: Any, decimals: int) -> str:
    """``value`` with ``decimals`` decimals (``242.9``); ``-0.0`` is written ``0.0``."""
    if is_missing(value):
        return MISSING
    text = f"{float(value):.{decimals}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def count(value: Any) -> str:
    """An integer count with thousands separated by commas (``80,957``)."""
    if is_missing(value):
        return MISSING
    return f"{int(round(float(value))):,}"


def plain(value: Any) -> str:
    """A setting as written in the config: the shortest form of a number (``0.5``, ``150``, ``0.001``)."""
    if is_missing(value):
        return MISSING
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return str(value).lower()
    v = float(value)
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else f"{v:g}"


def percent(fraction: Any, digits: int) -> str:
    """A probability or fraction as a percentage with ``digits`` significant digits (``4.9 %``)."""
    if is_missing(fraction):
        return MISSING
    return f"{sig(100.0 * float(fraction), digits, small=0.0)} %"


def signed_percent(value: Any, decimals: int) -> str:
    """A change in percent with its sign (``+0.4 %``, ``−2.7 %``, ``0.0 %``), ``value`` in percent."""
    if is_missing(value):
        return MISSING
    text = fixed(value, decimals)
    if float(text) > 0:
        text = "+" + text
    return text.replace("-", "−") + " %"


def paper_value(value: Any, small: float = 1e-3) -> str:
    """A number of the paper at the precision the paper prints it (the digits of its shortest repr); below
    ``small`` with a power of ten (:func:`sig`)."""
    if is_missing(value):
        return MISSING
    v = float(value)
    if v == 0:
        return "0"
    digits = len(f"{abs(v):e}".split("e")[0].rstrip("0").replace(".", "")) or 1
    return sig(v, digits, small=small)

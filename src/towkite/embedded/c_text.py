"""C literals of the generated sources: ``float`` constants and ``static const`` arrays."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def c_float(v: float) -> str:
    """The C ``float`` literal of ``v`` rounded to float32 (shortest repr, ``f`` suffix); rejects inf and NaN."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"cannot write a non-finite constant {v!r}")
    s = repr(float(np.float32(v)))
    if "e" not in s and "." not in s:
        s += ".0"
    return s + "f"


def c_array(ctype: str, name: str, values: Sequence, fmt: Callable[[Any], str] = str) -> str:
    """``static const <ctype> <name>[n] = {...};`` with eight values a line, each written by ``fmt``."""
    vals = [fmt(v) for v in values]
    rows = [", ".join(vals[i:i + 8]) for i in range(0, len(vals), 8)]
    return f"static const {ctype} {name}[{len(vals)}] = {{\n    " + ",\n    ".join(rows) + "\n};"

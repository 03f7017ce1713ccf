"""Argument checks shared by the verification modules."""

from __future__ import annotations

import math
from typing import Any

#: Float tolerance on times [s] and grid multiples [m].
TOL = 1e-9


def positive(key: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{key} = {value!r} is not a number; set a positive number") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{key} = {value!r} must be a finite number > 0")
    return v

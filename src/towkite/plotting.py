"""Matplotlib set-up shared by every figure: the Agg backend, and PNGs whose bytes depend only on the data."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from towkite.artifacts import replace_atomic  # noqa: E402

__all__ = ["plt", "save_png"]

#: Resolution of every PNG [dots per inch].
DPI = 150


def save_png(fig: plt.Figure, path: str | os.PathLike) -> Path:
    """Write ``fig`` to ``path`` as a PNG without metadata (deterministic bytes), atomically, and close it."""
    try:
        return replace_atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None}))
    finally:
        plt.close(fig)

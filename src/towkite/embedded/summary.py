"""The deployed network's firmware figures: its ``size.json`` and ``timing.json``, checked, then published as they are.

Rule ``firmware_summary`` publishes the primary model's two artifacts under the names the report reads
(:func:`publish_firmware_summary`). Both are read with :func:`towkite.artifacts.read_json_checked` and their figures
(:data:`~towkite.embedded.firmware.SIZE_FIGURES`, :data:`~towkite.embedded.timing.TIMING_FIGURES`) must be finite
numbers: an empty file, NaN, a missing figure or one that is not a number fails naming the file and the rule that
makes it, and nothing is published, so the report never shows a figure that was not measured.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from towkite.artifacts import read_json_checked, write_text_atomic
from towkite.embedded.firmware import SIZE_FIGURES
from towkite.embedded.timing import TIMING_FIGURES

__all__ = ["SIZE_RULE", "TIMING_RULE", "TIMING_POSITIVE", "check_figures", "publish_firmware_summary"]

#: The rules that make a model's ``size.json`` and ``timing.json`` (named in the fix of a refused file).
SIZE_RULE, TIMING_RULE = "firmware", "firmware_timing"
#: Figures of ``timing.json`` that must be positive: the clock [Hz], the cycles per instruction and the measured
#: SysTick ticks per instruction (every time of the file is divided by or multiplied with them).
TIMING_POSITIVE = ("clock_hz", "cpi_assumed", "ticks_per_instruction")


def check_figures(data: Mapping[str, Any], path: str | os.PathLike, rule: str, figures: Sequence[str], *,
                  positive: Sequence[str] = (), non_negative: bool = False, prefix: str = "") -> None:
    """Refuse figures of a JSON artifact that are not finite numbers.

    Parameters
    ----------
    data : mapping
        The artifact's content (or a part of it).
    path : path
        The artifact, named in the error.
    rule : str
        The rule that makes it, named in the fix.
    figures : sequence of str
        Keys of ``data`` that must be finite numbers (int or float, not bool).
    positive : sequence of str
        Those of them that must be > 0.
    non_negative : bool
        Whether every figure must be ≥ 0.
    prefix : str
        How the part is named in the error (``"q15."``).

    Raises
    ------
    ValueError
        Naming the file, the key, its value and the fix.
    """
    for key in figures:
        value = data.get(key)
        number = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if key in positive and not (number and value > 0):
            need = "a positive finite number"
        elif not number or (non_negative and value < 0):
            need = "a non-negative finite number" if non_negative else "a finite number"
        else:
            continue
        raise ValueError(f"{path}: {prefix}{key} = {value!r} is not {need}; delete it and rerun rule '{rule}' "
                         f"(snakemake --force {path})")


def publish_firmware_summary(*, size_json: str | os.PathLike, timing_json: str | os.PathLike,
                             size_out: str | os.PathLike, timing_out: str | os.PathLike) -> None:
    """Check a model's ``size.json`` and ``timing.json``, then copy each, byte for byte and atomically.

    Parameters
    ----------
    size_json, timing_json : path
        The primary model's artifacts (rules ``firmware`` and ``firmware_timing``).
    size_out, timing_out : path
        Where they are published. Nothing is written unless both pass.

    Raises
    ------
    FileNotFoundError, ValueError
        A file that is missing, empty, not JSON, holds NaN or inf, lacks a figure or holds one that is not a finite
        number (see :func:`check_figures`), naming the file and its rule.
    """
    size = read_json_checked(size_json, f"rule {SIZE_RULE!r}", required=(*SIZE_FIGURES, "q15"))
    check_figures(size, size_json, SIZE_RULE, SIZE_FIGURES, non_negative=True)
    if not isinstance(size["q15"], dict):
        raise ValueError(f"{size_json}: q15 = {size['q15']!r} is not the Q15 image's figures; delete it and rerun "
                         f"rule '{SIZE_RULE}' (snakemake --force {size_json})")
    check_figures(size["q15"], size_json, SIZE_RULE, SIZE_FIGURES, non_negative=True, prefix="q15.")
    timing = read_json_checked(timing_json, f"rule {TIMING_RULE!r}", required=TIMING_FIGURES)
    check_figures(timing, timing_json, TIMING_RULE, TIMING_FIGURES, positive=TIMING_POSITIVE)
    texts = [(Path(src).read_text(encoding="utf-8"), dst) for src, dst in ((size_json, size_out),
                                                                           (timing_json, timing_out))]
    for text, dst in texts:
        write_text_atomic(text, dst)

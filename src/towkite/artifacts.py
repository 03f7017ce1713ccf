"""Atomic artifact writing and checked reading: nothing half-written, a corrupt file named."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import pandas as pd


def _default_mode() -> int:
    """Permissions of a newly created file under the current umask (mkstemp alone would give 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _temp_beside(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, _default_mode())
    os.close(fd)
    return Path(tmp)


def write_parquet_atomic(frame: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write ``frame`` to ``path`` via a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        frame.to_parquet(tmp, index=False)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(data: Any, path: str | os.PathLike) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(text: str, path: str | os.PathLike) -> None:
    """Write ``text`` (UTF-8) to ``path`` via a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def replace_atomic(path: str | os.PathLike, writer: Callable[[Path], Any]) -> Path:
    """Call ``writer(tmp)`` on a temporary file beside ``path``, then rename it onto ``path`` atomically.

    For writers that need a file name (``torch.save``, ``fig.savefig``, ``DataFrame.to_csv``); the
    temporary name ends in ``.tmp``, so a writer that infers the format from the suffix must be told it.
    On any failure the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        writer(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_bytes_atomic(data: bytes, path: str | os.PathLike) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and an atomic rename."""
    replace_atomic(path, lambda tmp: tmp.write_bytes(data))


def read_parquet_checked(path: str | os.PathLike, rule: str = "merge") -> pd.DataFrame:
    """Read a Parquet artifact; a missing or corrupt file raises an error naming it and its rule."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; it is made by rule '{rule}' (snakemake {path})")
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise ValueError(f"{path} is not a readable Parquet file ({exc}); delete it and rerun rule '{rule}'") from exc

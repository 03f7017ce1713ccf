"""Atomic artifact writing and checked reading: nothing half-written, a corrupt file named.

Tables and JSON artifacts carry their own checksums (:mod:`towkite.integrity`): Parquet page checksums and a
digest of the footer, a top-level ``"sha256"`` in JSON. The readers here verify them.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Callable

import pandas as pd

from towkite.integrity import (
    PARQUET_DIGEST_KEY,
    PARQUET_READ_OPTIONS,
    PARQUET_WRITE_OPTIONS,
    check_json,
    check_schema,
    seal_schema,
    sealed_json_text,
)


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


def write_parquet_atomic(frame: pd.DataFrame | Any, path: str | os.PathLike,
                         metadata: dict[str, Any] | None = None) -> None:
    """Write ``frame`` to ``path`` via a temporary file in the same folder and an atomic rename.

    Parameters
    ----------
    frame : pandas.DataFrame or pyarrow.Table
        The table (a frame's index is not written). A ``pyarrow.Table`` read by :func:`read_table_checked` keeps
        its pandas metadata and gets a new seal; it is written one row group at a time
        (:func:`write_parquet_stream_atomic`), so a table of many chunks is never copied whole, and the file is the
        one its frame gives.
    path : path
        Destination.
    metadata : dict, optional
        Key-value metadata of the Parquet file: each value is stored as JSON under its key (read back with
        :func:`read_parquet_metadata`).

    The file has page checksums and a sealed footer (:func:`towkite.integrity.seal_schema`); the data pages are
    the same as without them.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if isinstance(frame, pa.Table) and frame.num_rows:
        write_parquet_stream_atomic([frame], path, metadata)
        return
    table = frame if isinstance(frame, pa.Table) else pa.Table.from_pandas(frame, preserve_index=False)
    table = table.replace_schema_metadata(_sealed_metadata(table.schema, metadata))
    path = Path(path)
    tmp = _temp_beside(path)
    try:
        pq.write_table(table, tmp, **PARQUET_WRITE_OPTIONS)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _sealed_metadata(schema: Any, metadata: dict[str, Any] | None) -> dict[bytes, bytes]:
    """``schema``'s key-value metadata without its old seal, ``metadata`` added as JSON, sealed anew."""
    digest = PARQUET_DIGEST_KEY.encode()
    kept = {k: v for k, v in (schema.metadata or {}).items() if k != digest}
    kept.update({k.encode(): json.dumps(v, sort_keys=True, allow_nan=False).encode()
                 for k, v in (metadata or {}).items()})
    return seal_schema(schema.with_metadata(kept)).metadata


#: Rows per row group: pyarrow's default for ``write_table`` (1024²), which :func:`write_parquet_stream_atomic`
#: cuts at too.
ROW_GROUP_ROWS = 1024 * 1024


def write_parquet_stream_atomic(tables: Iterable[Any], path: str | os.PathLike,
                                metadata: dict[str, Any] | None = None) -> int:
    """Write the concatenation of ``tables`` to ``path`` as :func:`write_parquet_atomic` writes its frame: the same
    file, byte for byte, holding one input table and one row group at a time, not the whole table.

    ``write_table`` cuts a table into row groups of :data:`ROW_GROUP_ROWS` rows and writes each column's pages from
    its chunks; a chunk boundary moves the pages' boundaries. Each row group here is combined into one chunk per
    column before it is written, so the pages are those of a one-chunk table.

    Parameters
    ----------
    tables : iterable of pyarrow.Table
        The parts in order (e.g. a generator reading a campaign's shards one by one), each with the fields of the
        first; the file's schema metadata is the first part's (a concatenation's), ``metadata`` added.
    path : path
        Destination.
    metadata : dict, optional
        As :func:`write_parquet_atomic`'s.

    Returns
    -------
    int
        The rows written.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = iter(tables)
    head: list[Any] = []
    for table in parts:  # up to the first part with rows: a table without any is written as write_table writes it
        head.append(table)
        if table.num_rows:
            break
    else:
        if not head:
            raise ValueError(f"no tables to write to {path}")
        write_parquet_atomic(pa.concat_tables(head), path, metadata)
        return 0
    schema = head[0].schema.with_metadata(_sealed_metadata(head[0].schema, metadata))
    path = Path(path)
    tmp = _temp_beside(path)
    rows = 0
    try:
        with pq.ParquetWriter(tmp, schema, **PARQUET_WRITE_OPTIONS) as writer:
            pending: list[Any] = []
            count = 0
            for table in itertools.chain(head, parts):
                pending.append(table.replace_schema_metadata(schema.metadata))
                count += table.num_rows
                while count >= ROW_GROUP_ROWS:
                    block = pa.concat_tables(pending)
                    writer.write_table(block.slice(0, ROW_GROUP_ROWS).combine_chunks(), row_group_size=ROW_GROUP_ROWS)
                    pending, count = [block.slice(ROW_GROUP_ROWS)], count - ROW_GROUP_ROWS
                    rows += ROW_GROUP_ROWS
            if count:
                writer.write_table(pa.concat_tables(pending).combine_chunks(), row_group_size=ROW_GROUP_ROWS)
                rows += count
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return rows


def read_parquet_metadata(path: str | os.PathLike, key: str) -> Any | None:
    """The JSON value stored under ``key`` in a Parquet file's key-value metadata, or None if absent.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        The file is not a readable Parquet file, or the value is not JSON.
    towkite.integrity.ChecksumError
        The key is there but the footer does not match its checksum (or carries none).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise ValueError(f"{path} is not a readable Parquet file ({exc}); delete it and rerun") from exc
    raw = (schema.metadata or {}).get(key.encode())
    if raw is None:
        return None
    check_schema(schema, path, "delete it and rerun the rule that makes it")
    try:
        return json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: metadata {key!r} is not JSON ({exc}); delete the file and rerun") from exc


def write_json_atomic(data: Any, path: str | os.PathLike, checksum: bool = True) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically.

    Parameters
    ----------
    data : object
        The content: a JSON object (a mapping) when ``checksum``.
    path : path
        Destination.
    checksum : bool
        Add the top-level ``"sha256"`` of the content (:func:`towkite.integrity.seal_json`), which
        :func:`read_json_checked` verifies. False only for a file whose bytes are its identity (a network's
        ``weights.json``).
    """
    path = Path(path)
    text = sealed_json_text(data) if checksum else json.dumps(data, indent=2, sort_keys=False) + "\n"
    tmp = _temp_beside(path)
    try:
        tmp.write_text(text, encoding="utf-8")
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

    For writers that need a file name (``fig.savefig``, ``DataFrame.to_csv``); the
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


def read_parquet_checked(path: str | os.PathLike, rule: str = "merge", columns: Sequence[str] | None = None,
                         filters: Sequence[tuple[str, str, Any]] | None = None) -> pd.DataFrame:
    """Read a Parquet artifact (all its columns, or only ``columns``; all its rows, or those ``filters`` keep, in
    ``pyarrow.parquet.read_table``'s form, e.g. ``[("run", "<", 100)]``); a missing or corrupt file, or a missing
    column, raises an error naming it and its rule.

    The pages' checksums are verified as they are read, and the footer against its digest
    (:func:`towkite.integrity.check_schema`): a damaged file is a :class:`towkite.integrity.ChecksumError` (a
    ``ValueError``), not data.
    """
    table = read_table_checked(path, rule, columns, filters)
    try:
        return table.to_pandas()
    except Exception as exc:  # a damaged pandas metadata that still matched would be a bug of the seal
        raise ValueError(f"{path} is not a readable Parquet file ({exc}); delete it and rerun rule '{rule}' "
                         f"(snakemake {path} --forcerun {rule})") from exc


def read_table_checked(path: str | os.PathLike, rule: str = "merge", columns: Sequence[str] | None = None,
                       filters: Sequence[tuple[str, str, Any]] | None = None) -> Any:
    """:func:`read_parquet_checked` as a ``pyarrow.Table`` (no pandas copy), for tables too large to copy."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; it is made by rule '{rule}' (snakemake {path})")
    fix = f"delete it and rerun rule '{rule}' (snakemake {path} --forcerun {rule})"
    try:
        names = pq.read_schema(path).names
        table = pq.read_table(path, columns=None if columns is None else [c for c in columns if c in names],
                              filters=None if filters is None else list(filters), use_pandas_metadata=True,
                              **PARQUET_READ_OPTIONS)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise ValueError(f"{path} is not a readable Parquet file ({exc}); delete it and rerun rule '{rule}'") from exc
    check_schema(table.schema, path, fix)
    missing = [c for c in columns or () if c not in names]
    if missing:
        raise ValueError(f"{path} has no column {', '.join(missing)}; it was made by another version of rule "
                         f"'{rule}': rerun it (snakemake {path} --forcerun {rule})")
    return table


def read_json_checked(path: str | os.PathLike, maker: str, required: tuple[str, ...] = (),
                      checksum: bool = True) -> Any:
    """Read a JSON artifact; a missing, empty, corrupt or incomplete file raises an error naming it and its maker.

    Parameters
    ----------
    path : path
        The artifact.
    maker : str
        What makes it, named in the fix (e.g. ``"rule 'fit_psat'"`` or ``"make bench"``).
    required : tuple of str
        Top-level keys the file must have (it must then be a JSON object).
    checksum : bool
        Verify the file's ``"sha256"`` (:func:`towkite.integrity.check_json`); every JSON artifact of the
        pipeline has one except a network's ``weights.json``.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        The file is empty or not valid JSON, holds NaN or inf, or lacks a required key.
    towkite.integrity.ChecksumError
        Its content does not match its ``"sha256"`` field, or it has none (unless ``checksum`` is False).

    Returns
    -------
    object
        The content, without the checksum field.
    """
    path = Path(path)
    fix = f"delete it and rerun {maker}"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; it is made by {maker}")
    text = path.read_text(encoding="utf-8")
    if not text.strip():
        raise ValueError(f"{path} is empty; {fix}")

    def _refuse_constant(name: str) -> Any:
        raise ValueError(f"{path} holds {name}, which is not JSON; {fix}")

    def _finite_float(literal: str) -> float:
        value = float(literal)
        if not math.isfinite(value):
            raise ValueError(f"{path} holds {literal}, which overflows to {value}; {fix}")
        return value

    try:
        data = json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); {fix}") from None
    if checksum:
        data = check_json(data, path, fix)
    if required:
        missing = [k for k in required if not isinstance(data, dict) or k not in data]
        if missing:
            raise ValueError(f"{path} lacks {missing}; {fix}")
    return data

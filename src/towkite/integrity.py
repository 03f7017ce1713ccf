"""Checksums an artifact carries inside itself, so that a damaged file is refused rather than read.

Parquet
    Every table is written with page checksums (a CRC-32 per data page, ``write_page_checksum``) and read with
    their verification (``page_checksum_verification``). The footer is not covered by those: its schema (column
    names and types) and its key-value metadata (the pandas metadata, the campaign record) are sealed by a
    SHA-256 stored under :data:`PARQUET_DIGEST_KEY`, verified against the schema a reader actually got (pyarrow
    keeps two copies of the metadata, the plain one and the one inside ``ARROW:schema``; which one a read uses
    depends on the call, so the check is made on the schema of the read itself).
JSON
    A JSON artifact is an object with a top-level :data:`JSON_CHECKSUM_FIELD` (``"sha256"``, written last): the
    SHA-256 of the canonical serialization (:func:`canonical_json`) of the object without that field. The file
    stays indented and readable, any reformatting that keeps the values keeps it valid, and a changed value, key
    or the checksum itself is refused.

Files whose bytes are their identity
    A network's ``weights.json`` (certificates and campaign records state its SHA-256) and its ``model.pt`` are
    written as they are; their SHA-256 are listed in a sidecar :data:`SUMS_NAME` beside them, in the format of
    ``sha256sum`` (``sha256sum -c SHA256SUMS`` verifies them by hand), which their readers verify
    (:func:`check_sums`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["PARQUET_DIGEST_KEY", "JSON_CHECKSUM_FIELD", "PARQUET_WRITE_OPTIONS", "PARQUET_READ_OPTIONS",
           "canonical_json", "sha256_hex", "seal_schema", "check_schema", "seal_json", "check_json",
           "sealed_json_text", "ChecksumError", "SUMS_NAME", "sums_text", "check_sums"]

#: Key of the footer digest in a table's Parquet key-value metadata.
PARQUET_DIGEST_KEY = "towkite.sha256"
#: Top-level field of a JSON artifact that holds its checksum.
JSON_CHECKSUM_FIELD = "sha256"
#: Keyword arguments of ``pyarrow.parquet.write_table`` for every table of the project.
PARQUET_WRITE_OPTIONS: Mapping[str, Any] = {"write_page_checksum": True}
#: Keyword arguments of ``pyarrow.parquet.read_table`` / ``ParquetFile`` for every table the project reads.
PARQUET_READ_OPTIONS: Mapping[str, Any] = {"page_checksum_verification": True}
#: Name of the sidecar listing the SHA-256 of the files beside it (``sha256sum`` format).
SUMS_NAME = "SHA256SUMS"


class ChecksumError(ValueError):
    """An artifact whose content does not match the checksum it carries (or that carries none)."""


def canonical_json(value: Any) -> bytes:
    """The canonical serialization a checksum is taken over: sorted keys, no whitespace, UTF-8, no NaN."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()


def sha256_hex(data: bytes) -> str:
    """SHA-256 of ``data`` (hex)."""
    return hashlib.sha256(data).hexdigest()


# ------------------------------------------------------------------------------------------------ Parquet
def _fields(schema: Any) -> dict[str, str]:
    return {field.name: f"{field.type}{'' if field.nullable else ' not null'}" for field in schema}


def _footer_digest(fields: Mapping[str, str], metadata: Mapping[bytes, bytes]) -> str:
    meta = {k.decode("utf-8", "replace"): v.decode("utf-8", "replace") for k, v in metadata.items()
            if k != PARQUET_DIGEST_KEY.encode()}
    return sha256_hex(canonical_json({"fields": dict(fields), "metadata": meta}))


def seal_schema(schema: Any) -> Any:
    """``schema`` (a ``pyarrow.Schema``) with the digest of its fields and metadata added to its metadata.

    The digest's value is JSON: ``{"fields": {name: type}, "sha256": hex}``; the field list lets a reader of a
    subset of the columns check the ones it got.
    """
    fields = _fields(schema)
    metadata = dict(schema.metadata or {})
    seal = {"fields": fields, "sha256": _footer_digest(fields, metadata)}
    return schema.with_metadata({**metadata, PARQUET_DIGEST_KEY.encode(): canonical_json(seal)})


def check_schema(schema: Any, path: str | os.PathLike, fix: str) -> None:
    """Refuse a table whose footer (the schema a read returned, of all or some columns) is not the one sealed.

    Parameters
    ----------
    schema : pyarrow.Schema
        The schema of the read (``pyarrow.parquet.read_schema`` or the table ``read_table`` returned).
    path : path
        The file, for the message.
    fix : str
        What to do, for the message (e.g. ``"delete it and rerun rule 'merge'"``).

    Raises
    ------
    ChecksumError
        The digest is missing, unreadable or differs, or a column is not among the sealed ones.
    """
    metadata = dict(schema.metadata or {})
    raw = metadata.get(PARQUET_DIGEST_KEY.encode())
    if raw is None:
        raise ChecksumError(f"{path} carries no checksum ({PARQUET_DIGEST_KEY!r} metadata): it was written by "
                            f"another program or an older version of this pipeline; {fix}")
    try:
        seal = json.loads(raw)
        sealed_fields, digest = dict(seal["fields"]), str(seal["sha256"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ChecksumError(f"{path}: its checksum metadata is damaged ({exc}); {fix}") from None
    got = _fields(schema)
    changed = sorted(name for name, kind in got.items() if sealed_fields.get(name) != kind)
    if changed or _footer_digest(sealed_fields, metadata) != digest:
        what = f"columns {changed} differ from those written" if changed else "its metadata differs from that written"
        raise ChecksumError(f"{path} is damaged: {what} (SHA-256 of the footer does not match); {fix}")


# --------------------------------------------------------------------------------------------------- JSON
def seal_json(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with its checksum as the last top-level field :data:`JSON_CHECKSUM_FIELD`.

    Raises
    ------
    TypeError
        ``data`` is not a mapping, or already has the field.
    """
    if not isinstance(data, Mapping) or JSON_CHECKSUM_FIELD in data:
        raise TypeError(f"a checksummed JSON artifact is an object without a {JSON_CHECKSUM_FIELD!r} field")
    # through JSON once, so that the checksum is of what a reader parses (tuples become lists, keys strings)
    body = json.loads(json.dumps(dict(data), allow_nan=False))
    return {**body, JSON_CHECKSUM_FIELD: sha256_hex(canonical_json(body))}


def sealed_json_text(data: Mapping[str, Any], indent: int = 2) -> str:
    """The text of a checksummed JSON artifact: ``data`` with its checksum, indented, newline-terminated."""
    return json.dumps(seal_json(data), indent=indent, ensure_ascii=False, allow_nan=False) + "\n"


def check_json(data: Any, path: str | os.PathLike, fix: str) -> dict[str, Any]:
    """Verify a parsed JSON artifact against its checksum and return it without the checksum field.

    Raises
    ------
    ChecksumError
        ``data`` is not an object, has no checksum, or its content does not match it.
    """
    if not isinstance(data, dict) or not isinstance(data.get(JSON_CHECKSUM_FIELD), str):
        raise ChecksumError(f"{path} carries no checksum (a top-level {JSON_CHECKSUM_FIELD!r} field): it was "
                            f"written by another program or an older version of this pipeline; {fix}")
    body = {k: v for k, v in data.items() if k != JSON_CHECKSUM_FIELD}
    try:
        text = canonical_json(body)
    except ValueError:  # NaN or inf: never written by the pipeline (allow_nan=False)
        raise ChecksumError(f"{path} holds NaN or inf, which is not JSON; {fix}") from None
    if sha256_hex(text) != data[JSON_CHECKSUM_FIELD]:
        raise ChecksumError(f"{path} is damaged: its content does not match its SHA-256 "
                            f"({JSON_CHECKSUM_FIELD!r} field); {fix}")
    return body


# ------------------------------------------------------------------------------------- sidecar SHA256SUMS
def sums_text(paths: list[Path]) -> str:
    """The text of a :data:`SUMS_NAME` sidecar for ``paths`` (files of one folder): ``<sha256>  <name>`` lines."""
    return "".join(f"{sha256_hex(Path(p).read_bytes())}  {Path(p).name}\n" for p in sorted(paths, key=str))


def check_sums(path: str | os.PathLike, fix: str, required: bool = False) -> None:
    """Verify ``path`` against the :data:`SUMS_NAME` sidecar in its folder.

    Parameters
    ----------
    path : path
        The file (e.g. a network's ``weights.json``).
    fix : str
        What to do, for the message.
    required : bool
        Refuse a file without a sidecar (in the pipeline, where the rule that makes the file writes one); else a
        missing sidecar is no error (a file made by hand or by a test).

    Raises
    ------
    ChecksumError
        The sidecar is missing (when ``required``) or does not list the file, or the file's SHA-256 differs.
    """
    path = Path(path)
    sums = path.parent / SUMS_NAME
    if not sums.exists():
        if required:
            raise ChecksumError(f"{path} has no {sums} listing its SHA-256; {fix}")
        return
    listed = {}
    for line in sums.read_text(encoding="utf-8", errors="replace").splitlines():
        digest, _, name = line.partition("  ")
        listed[name] = digest
    if path.name not in listed:
        raise ChecksumError(f"{sums} does not list {path.name}; {fix}")
    if sha256_hex(path.read_bytes()) != listed[path.name]:
        raise ChecksumError(f"{path} is damaged: its SHA-256 is not the one {sums} lists; {fix}")

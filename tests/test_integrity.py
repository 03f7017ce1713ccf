"""Artifacts carry their checksums: single-bit flips in a campaign table or a JSON artifact are refused, not read."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pandas as pd
import pytest

from towkite.artifacts import read_json_checked, read_parquet_checked, write_json_atomic, write_parquet_atomic
from towkite.integrity import ChecksumError, sealed_json_text
from towkite.sim.closed_loop import COLUMNS
from towkite.sim.records import RECORD_KEY, read_record

#: Single-bit flips per file, and the largest share of them that may read silently (without error, other data).
FLIPS, SILENT_SHARE = 400, 0.01


def _campaign_frame(runs: int = 2, steps: int = 40) -> pd.DataFrame:
    """A small table with the campaign columns (floats, integers, booleans, strings)."""
    rng = np.random.default_rng(0)
    n = runs * steps
    frame = pd.DataFrame({c: rng.normal(size=n) for c in COLUMNS})
    frame["campaign"], frame["controller"] = "test_rnmpc_eta0", "rnmpc"
    frame["run"], frame["seed"] = np.repeat(np.arange(runs), steps), 8
    frame["t"] = np.tile(np.arange(steps) * 0.15, runs)
    frame["ctrl"] = rng.random(n) < 0.5
    frame["status"] = np.where(rng.random(n) < 0.9, "ok", "Infeasible|fallback:prev_plan")
    return frame


def _flips(data: bytes, n: int, seed: int):
    rng = np.random.default_rng(seed)
    for bit in rng.choice(len(data) * 8, size=n, replace=False):
        damaged = bytearray(data)
        damaged[bit // 8] ^= 1 << (bit % 8)
        yield bytes(damaged)


def _silent_parquet_flips(path, n: int) -> tuple[int, int]:
    """(silent, refused) of ``n`` single-bit flips of ``path``: silent = the data or the record read differ."""
    original = path.read_bytes()
    frame, record = read_parquet_checked(path), read_record(path)
    silent = refused = 0
    for damaged in _flips(original, n, seed=20261225):
        path.write_bytes(damaged)
        try:
            got, got_record = read_parquet_checked(path), read_record(path)
        except ValueError:  # ChecksumError, or a file pyarrow cannot read
            refused += 1
            continue
        if not (got.equals(frame) and list(got.columns) == list(frame.columns)
                and (got.dtypes == frame.dtypes).all() and got_record == record):
            silent += 1
    path.write_bytes(original)
    return silent, refused


def test_bit_flips_in_a_campaign_table_are_refused(tmp_path):
    path = tmp_path / "shard-0.parquet"
    record = {"campaign": "test_rnmpc_eta0", "eta_used": 0.0, "depends": {"seed": "ab" * 32}}
    write_parquet_atomic(_campaign_frame(), path, metadata={RECORD_KEY: record})
    silent, refused = _silent_parquet_flips(path, FLIPS)
    # measured: 0 of 400 read silently (page checksums + the sealed footer); 186 of 400 with the code before
    assert silent <= SILENT_SHARE * FLIPS, f"{silent} of {FLIPS} single-bit flips read without error"
    assert refused > FLIPS / 2


def test_the_checked_reader_reads_what_pandas_reads(tmp_path):
    path = tmp_path / "t.parquet"
    write_parquet_atomic(_campaign_frame(), path)
    pd.testing.assert_frame_equal(read_parquet_checked(path), pd.read_parquet(path), check_exact=True)
    sub = read_parquet_checked(path, columns=["run", "status"])
    pd.testing.assert_frame_equal(sub, pd.read_parquet(path, columns=["run", "status"]), check_exact=True)


def test_a_table_without_checksum_or_with_a_changed_footer_is_refused(tmp_path):
    path = tmp_path / "t.parquet"
    _campaign_frame().to_parquet(path)  # another writer: no footer digest
    with pytest.raises(ChecksumError, match=r"carries no checksum .* delete it and rerun rule 'merge'"):
        read_parquet_checked(path)
    write_parquet_atomic(_campaign_frame(), path, metadata={RECORD_KEY: {"eta_used": 0.5}})
    # one bit of the record in the copy of the schema that pyarrow reads (base64 in the footer's ARROW:schema)
    data = path.read_bytes()
    found = re.compile(rb"[A-Za-z0-9+/]{64,}={0,2}").search(data, data.index(b"ARROW:schema"))
    start, end = found.span()
    schema = base64.b64decode(data[start:end]).replace(b'"eta_used": 0.5', b'"eta_used": 0.4')
    path.write_bytes(data[:start] + base64.b64encode(schema) + data[end:])
    with pytest.raises(ChecksumError, match=rf"{path} is damaged: its metadata differs"):
        read_record(path)


def test_bit_flips_in_a_json_artifact_are_refused(tmp_path):
    path = tmp_path / "psat.json"
    content = {"eta": 0.5, "eta_source": "computed", "rule": {"confidence": 0.95, "campaigns": ["a", "b"]}}
    write_json_atomic(content, path)
    text = path.read_text()
    assert json.loads(text)["sha256"] and text.startswith('{\n  "eta": 0.5')  # readable, checksum last
    assert read_json_checked(path, "rule 'fit_psat'") == content
    original, silent = path.read_bytes(), 0
    for damaged in _flips(original, 300, seed=7):
        path.write_bytes(damaged)
        try:
            got = read_json_checked(path, "rule 'fit_psat'")
        except (ValueError, UnicodeDecodeError):
            continue
        silent += got != content
    assert silent == 0, f"{silent} of 300 single-bit flips read as other content"


def test_json_checksum_names_the_file_and_survives_reformatting(tmp_path):
    path = tmp_path / "timing.json"
    path.write_text(sealed_json_text({"ekf_ms": 1.2, "nn_ms": 0.3}))
    reformatted = json.dumps(json.loads(path.read_text()), indent=4, sort_keys=True)
    path.write_text(reformatted)
    assert read_json_checked(path, "rule 'firmware_timing'") == {"ekf_ms": 1.2, "nn_ms": 0.3}
    path.write_text(reformatted.replace("1.2", "1.3"))
    with pytest.raises(ChecksumError, match=rf"{path} is damaged.*rerun rule 'firmware_timing'"):
        read_json_checked(path, "rule 'firmware_timing'")
    path.write_text('{"ekf_ms": 1.2}')
    with pytest.raises(ChecksumError, match="carries no checksum"):
        read_json_checked(path, "rule 'firmware_timing'")


def test_weights_json_keeps_its_bytes_and_is_checked_through_the_sidecar(tmp_path):
    """weights.json is written as before (its SHA-256 is the network's identity); SHA256SUMS beside it lists it and
    model.pt, and a flipped bit in either is refused by their readers."""
    from towkite.integrity import SUMS_NAME, check_sums, sums_text
    from towkite.policy.network import load_weights, random_weights
    from towkite.policy.training import _write_json

    weights = random_weights(seed=3)
    path = tmp_path / "weights.json"
    _write_json(weights)(path)
    assert path.read_text() == json.dumps(weights, indent=1) + "\n"  # the bytes of before: no field of ours
    (tmp_path / "model.pt").write_bytes(b"a model")
    (tmp_path / SUMS_NAME).write_text(sums_text([tmp_path / "model.pt", path]))
    assert (tmp_path / SUMS_NAME).read_text().splitlines()[1].endswith("  weights.json")  # sha256sum -c reads it
    check_sums(path, "retrain it", required=True)
    load_weights(path)
    original, refused = path.read_bytes(), 0
    for damaged in _flips(original, 50, seed=3):
        path.write_bytes(damaged)
        with pytest.raises(ChecksumError, match=rf"{path} is damaged: its SHA-256 is not the one .*; retrain it"):
            check_sums(path, "retrain it")
        refused += 1
    assert refused == 50
    (tmp_path / SUMS_NAME).unlink()
    check_sums(path, "retrain it")  # a file made by hand: no sidecar, nothing to check
    with pytest.raises(ChecksumError, match="has no .*SHA256SUMS listing its SHA-256"):
        check_sums(path, "retrain it", required=True)

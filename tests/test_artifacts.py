"""Atomic artifact writers: the final file has the permissions of an ordinary new file."""

import os
import stat

import pandas as pd
import pytest

from towkite.artifacts import write_json_atomic, write_parquet_atomic


def test_atomic_writes_respect_the_umask_not_mkstemps_0600(tmp_path):
    old = os.umask(0o022)
    try:
        write_parquet_atomic(pd.DataFrame({"a": [1]}), tmp_path / "a.parquet")
        write_json_atomic({"a": 1}, tmp_path / "a.json")
    finally:
        os.umask(old)
    for name in ("a.parquet", "a.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644


def test_read_json_checked_names_the_file_and_the_fix(tmp_path):
    import pytest

    from towkite.artifacts import read_json_checked

    good = tmp_path / "timing.json"
    good.write_text('{"ekf_ms": 1.2}')
    assert read_json_checked(good, "rule 'firmware_timing'", required=("ekf_ms",), checksum=False) == {"ekf_ms": 1.2}
    for text, match in (("", "is empty"), ("{oops", "is not valid JSON"), ('{"ekf_ms": NaN}', "holds NaN"),
                        ('{"ekf_ms": 1e999}', "overflows to inf"), ("{}", r"lacks \['ekf_ms'\]")):
        good.write_text(text)
        with pytest.raises(ValueError, match=match) as err:
            read_json_checked(good, "rule 'firmware_timing'", required=("ekf_ms",), checksum=False)
        assert str(good) in str(err.value) and "rerun rule 'firmware_timing'" in str(err.value)
    with pytest.raises(FileNotFoundError, match="made by rule 'guarantee'"):
        read_json_checked(tmp_path / "missing.json", "rule 'guarantee'")


def test_a_table_of_many_chunks_is_written_as_the_file_its_frame_gives(tmp_path):
    """rule merge joins its shards' Arrow tables (many chunks) and writes them a row group at a time: the file is
    byte for byte the one the joined frame gives, across a row-group boundary and the shards' chunk boundaries."""
    import numpy as np
    import pyarrow as pa

    from towkite.artifacts import ROW_GROUP_ROWS, read_table_checked

    n = ROW_GROUP_ROWS + 300_000
    frame = pd.DataFrame({"run": np.arange(n) // 1400, "t": (np.arange(n) % 1400) * 0.05,
                          "status": np.where(np.arange(n) % 3 == 0, "Solve_Succeeded", "")})
    cuts = (0, 400_000, 1_100_000, n)
    for i, (a, b) in enumerate(zip(cuts, cuts[1:])):
        write_parquet_atomic(frame.iloc[a:b].reset_index(drop=True), tmp_path / f"part{i}.parquet", {"r": i})
    joined = pa.concat_tables([read_table_checked(tmp_path / f"part{i}.parquet") for i in range(3)])
    assert joined["t"].num_chunks > 3
    write_parquet_atomic(frame, tmp_path / "frame.parquet", {"r": "all"})
    write_parquet_atomic(joined, tmp_path / "joined.parquet", {"r": "all"})
    assert (tmp_path / "joined.parquet").read_bytes() == (tmp_path / "frame.parquet").read_bytes()


def test_tables_written_one_at_a_time_give_the_file_of_their_concatenation(tmp_path):
    """rule merge writes a campaign's shards one after another (write_parquet_stream_atomic): the file is byte for
    byte the one their joined table and their frame give, across row-group and part boundaries, with a part that
    ends exactly on a row group and an empty part; no tables is an error."""
    import numpy as np
    import pyarrow as pa

    from towkite.artifacts import ROW_GROUP_ROWS, read_parquet_checked, read_table_checked, write_parquet_stream_atomic

    n = 2 * ROW_GROUP_ROWS + 300_000
    frame = pd.DataFrame({"run": np.arange(n) // 1400, "t": (np.arange(n) % 1400) * 0.05,
                          "status": np.where(np.arange(n) % 3 == 0, "Solve_Succeeded", "")})
    cuts = (0, 400_000, 400_000, ROW_GROUP_ROWS, 1_900_000, n)
    for i, (a, b) in enumerate(zip(cuts, cuts[1:])):
        write_parquet_atomic(frame.iloc[a:b].reset_index(drop=True), tmp_path / f"part{i}.parquet", {"r": i})
    parts = [tmp_path / f"part{i}.parquet" for i in range(len(cuts) - 1)]
    write_parquet_atomic(frame, tmp_path / "frame.parquet", {"r": "all"})
    rows = write_parquet_stream_atomic((read_table_checked(p) for p in parts), tmp_path / "stream.parquet",
                                       {"r": "all"})
    assert rows == n
    assert (tmp_path / "stream.parquet").read_bytes() == (tmp_path / "frame.parquet").read_bytes()
    joined = pa.concat_tables([read_table_checked(p) for p in parts])
    write_parquet_atomic(joined, tmp_path / "joined.parquet", {"r": "all"})
    assert (tmp_path / "joined.parquet").read_bytes() == (tmp_path / "stream.parquet").read_bytes()
    small = frame.iloc[:10].reset_index(drop=True)
    write_parquet_atomic(small, tmp_path / "small.parquet")
    write_parquet_stream_atomic([read_table_checked(tmp_path / "small.parquet")], tmp_path / "small2.parquet")
    pd.testing.assert_frame_equal(read_parquet_checked(tmp_path / "small2.parquet"), small)
    with pytest.raises(ValueError, match="no tables to write"):
        write_parquet_stream_atomic([], tmp_path / "none.parquet")

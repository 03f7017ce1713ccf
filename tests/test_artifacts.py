"""Atomic artifact writers: the final file has the permissions of an ordinary new file."""

import os
import stat

import pandas as pd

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

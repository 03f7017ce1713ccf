"""Campaign tables carry their own record; consumers refuse a table made for something else; failure budget."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import REPO
from towkite.artifacts import write_parquet_atomic
from towkite.integrity import canonical_json, sha256_hex
from towkite.sim.records import (
    RECORD_KEY,
    FailureBudgetExceeded,
    campaign_record,
    check_failure_budget,
    check_record,
    failure_counts,
    read_record,
)
from towkite.verify.backoff import read_backoff

SMOKE = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())


def _table(statuses):
    n = len(statuses)
    return pd.DataFrame({"run": 0, "t": np.arange(n) * 0.15, "ctrl": True, "status": statuses, "u": 0.0})


def _write(path, name, eta_used=0.0, sha=None):
    spec = SMOKE["campaigns"][name]
    write_parquet_atomic(_table(["ok"] * 3), path, metadata={RECORD_KEY: campaign_record(name, spec, eta_used, sha)})


def test_a_table_carries_its_record_and_a_swapped_one_is_refused(tmp_path):
    path = tmp_path / "nn_eta0_tc150.parquet"
    _write(path, "nn_eta0_tc150", sha="ab" * 32)
    rec = check_record(path, "nn_eta0_tc150", SMOKE["campaigns"]["nn_eta0_tc150"], network_sha256="ab" * 32)
    assert rec["spec"]["t_c"] == 0.15 and rec["eta_used"] == 0.0
    # another campaign's table copied over this one: refused, naming what differs and the fix
    _write(path, "nn_eta_tc100", eta_used=0.5)
    with pytest.raises(ValueError) as err:
        check_record(path, "nn_eta0_tc150", SMOKE["campaigns"]["nn_eta0_tc150"])
    msg = str(err.value)
    assert "campaign: recorded 'nn_eta_tc100'" in msg and "eta: recorded 'backoff'" in msg and "t_c" in msg
    assert f"snakemake {path} --forcerun simulate" in msg


def test_a_stale_backoff_or_network_is_refused(tmp_path):
    path = tmp_path / "t.parquet"
    _write(path, "nn_eta_tc150", eta_used=0.5, sha="cd" * 32)
    spec = SMOKE["campaigns"]["nn_eta_tc150"]
    check_record(path, "nn_eta_tc150", spec, eta_used=0.5, network_sha256="cd" * 32)
    with pytest.raises(ValueError, match=r"eta flown: recorded 0.5 m, the verified backoff is 1.0 m"):
        check_record(path, "nn_eta_tc150", spec, eta_used=1.0)
    with pytest.raises(ValueError, match="network: recorded sha256 cdcdcdcdcdcd"):
        check_record(path, "nn_eta_tc150", spec, network_sha256="ef" * 32)


def test_a_table_without_record_is_refused(tmp_path):
    path = tmp_path / "x.parquet"
    _table(["ok"]).to_parquet(path)
    with pytest.raises(ValueError, match="carries no campaign record"):
        read_record(path)


def test_failure_budget():
    ok = ["ok"] * 994
    fail = ["Line_Search_Failed|fallback:prev_plan"] * 6
    counts = failure_counts(_table(ok + fail))
    assert counts == {"calls": 1000, "failed": 6, "by_status": {"Line_Search_Failed|fallback:prev_plan": 6, "ok": 994}}
    # 6 failures in 1000 calls: over the count (5) but under the rate (1 %): passes
    assert check_failure_budget(_table(ok + fail), "c", 0.01, 5)["rate"] == pytest.approx(0.006)
    check_failure_budget(_table(["ok"] * 39 + fail[:1]), "smoke", 0.01, 5)  # 1 of 40 (2.5 %): under the count
    with pytest.raises(FailureBudgetExceeded) as err:
        check_failure_budget(_table(["ok"] * 100 + fail), "c", 0.01, 5)  # 6 of 106: over both
    assert "campaign 'c': 6 of 106" in str(err.value) and "Line_Search_Failed|fallback:prev_plan: 6" in str(err.value)
    assert "failure_budget.max_rate" in str(err.value)


def _psat(tmp_path, **data):
    path = tmp_path / "psat.json"
    try:
        data = {**data, "sha256": sha256_hex(canonical_json(data))}  # with its checksum
    except ValueError:  # NaN: no checksum can be taken, as the pipeline never writes one
        pass
    path.write_text(json.dumps(data))
    return path


def test_read_backoff_checks_eta_against_its_own_record(tmp_path):
    assert read_backoff(_psat(tmp_path, eta=0.5, eta_computed=0.5, eta_override=None, eta_source="computed")) == 0.5
    assert read_backoff(_psat(tmp_path, eta=5.0, eta_computed=0.5, eta_override=5.0, eta_source="override")) == 5.0
    with pytest.raises(ValueError, match="does not match its own record"):
        read_backoff(_psat(tmp_path, eta=3.0, eta_computed=0.5, eta_override=None, eta_source="computed"))
    with pytest.raises(ValueError, match="carries no checksum"):  # a NaN record is no record (nor checksummed)
        read_backoff(_psat(tmp_path, eta=3.0, eta_computed=float("nan"), eta_override=None, eta_source="computed"))
    with pytest.raises(ValueError, match="above the largest backoff"):
        read_backoff(_psat(tmp_path, eta=1e6, eta_computed=0.5, eta_override=None, eta_source="computed"))


def test_the_figures_and_the_report_check_every_campaign_table_they_read(tmp_path):
    from towkite.sim.records import check_records

    good, swapped = tmp_path / "test_rnmpc_eta.parquet", tmp_path / "nn_eta_tc150.parquet"
    _write(good, "test_rnmpc_eta", eta_used=0.5)
    _write(swapped, "test_rnmpc_eta", eta_used=0.5)  # the RNMPC table copied over the network's
    tables = {"camp_rnmpc": {"campaign": "test_rnmpc_eta", "spec": SMOKE["campaigns"]["test_rnmpc_eta"]},
              "camp_nn": {"campaign": "nn_eta_tc150", "spec": SMOKE["campaigns"]["nn_eta_tc150"]},
              "camp_speed": {"campaign": "test_rnmpc_eta0", "spec": SMOKE["campaigns"]["test_rnmpc_eta0"]}}
    check_records({"camp_rnmpc": str(good)}, tables)  # camp_speed is not an input here: skipped
    with pytest.raises(ValueError, match="is not the table campaign 'nn_eta_tc150' asks for"):
        check_records({"camp_rnmpc": str(good), "camp_nn": str(swapped)}, tables)

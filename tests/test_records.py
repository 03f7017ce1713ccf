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


# ------------------------------------------------------------------------------ what a table was flown with
def _depends(config, name):
    from towkite.sim.dependencies import campaign_dependencies, campaign_sections

    return campaign_dependencies(config["campaigns"][name], campaign_sections(config, name))


def test_a_shard_flown_with_another_seed_is_refused_naming_the_section(tmp_path):
    """The stale shard of another config (seed 8) in a smoke results/ tree: its spec is the same, its seed not."""
    name = "test_rnmpc_eta0"
    other = {**SMOKE, "seed": 8}
    path = tmp_path / name / "shard-0.parquet"
    record = {**campaign_record(name, SMOKE["campaigns"][name], 0.0, None, _depends(other, name)), "shard": 0,
              "shards": 1}
    write_parquet_atomic(_table(["ok"] * 3), path, metadata={RECORD_KEY: record})
    check_record(path, name, SMOKE["campaigns"][name], depends=_depends(other, name))
    with pytest.raises(ValueError) as err:
        check_record(path, name, SMOKE["campaigns"][name], depends=_depends(SMOKE, name))
    msg = str(err.value)
    assert f"{path} was flown with another `seed:` section than this config's" in msg
    assert f"rerun it: snakemake --cores 1 --force {path}" in msg and "`nmpc:`" not in msg


def test_every_section_a_campaign_depends_on_is_named_and_train_is_not_among_them():
    from towkite.sim.dependencies import campaign_sections

    rnmpc, nn = _depends(SMOKE, "test_rnmpc_eta0"), _depends(SMOKE, "nn_eta0_tc150")
    assert set(rnmpc) == {"campaign", "seed", "kite", "sim", "ekf", "draws", "nmpc", "nmpc_solver", "code"}
    assert set(nn) == set(rnmpc) - {"nmpc", "nmpc_solver"}  # a network depends on the NMPC through its weights only
    hil = next(n for n, c in SMOKE["campaigns"].items() if c.get("source") == "hil")
    assert set(campaign_sections(SMOKE, hil)) == {"seed", "kite", "sim", "ekf", "draws", "firmware"}
    retrained = {**SMOKE, "train": {**SMOKE["train"], "max_epochs": SMOKE["train"]["max_epochs"] + 1}}
    assert all(_depends(retrained, n) == _depends(SMOKE, n) for n in SMOKE["campaigns"])
    renmpc = {**SMOKE, "nmpc": {**SMOKE["nmpc"], "w_u": 2 * SMOKE["nmpc"]["w_u"]}}
    assert _depends(renmpc, "test_rnmpc_eta0")["nmpc"] != rnmpc["nmpc"] and _depends(renmpc, "nn_eta0_tc150") == nn
    # the flying solver's options are a dependency, a reference solver's are not
    solver = SMOKE["nmpc_solver"]
    assert solver["name"] == "tree_ip"
    retol = {**SMOKE, "nmpc_solver": {**solver, "tree_ip": {**solver["tree_ip"], "tol": 1e-5}}}
    assert _depends(retol, "test_rnmpc_eta0")["nmpc_solver"] != rnmpc["nmpc_solver"]
    refatrop = {**SMOKE, "nmpc_solver": {**solver, "fatrop": {**solver["fatrop"], "tol": 1e-5}}}
    assert _depends(refatrop, "test_rnmpc_eta0") == rnmpc


def test_a_table_of_another_simulator_version_or_without_dependencies_is_refused(tmp_path):
    from towkite.sim.dependencies import SIMULATOR_VERSION, campaign_dependencies, campaign_sections

    name = "nn_eta0_tc150"
    spec, sections = SMOKE["campaigns"][name], campaign_sections(SMOKE, name)
    path = tmp_path / "t.parquet"
    old = campaign_dependencies(spec, sections, SIMULATOR_VERSION - 1)
    write_parquet_atomic(_table(["ok"]), path, metadata={RECORD_KEY: campaign_record(name, spec, 0.0, None, old)})
    with pytest.raises(ValueError, match=r"another simulator version .* snakemake --cores 2 .* --forcerun simulate"):
        check_record(path, name, spec, depends=_depends(SMOKE, name))
    _write(path, name)  # a record without `depends`
    with pytest.raises(ValueError, match="records no dependencies"):
        check_record(path, name, spec, depends=_depends(SMOKE, name))

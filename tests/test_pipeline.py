"""The Snakemake pipeline end to end: smoke artifacts, dry run of the paper config, config validation,
shard invariance and recovery from an interrupted run.

Every run happens in a temporary copy of the workflow (``conftest.copy_workflow``); the paper config is
only ever dry-run.
"""

from __future__ import annotations

import base64
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import copy_workflow, snakemake, snakemake_executable
from towkite.campaign import LABEL_COLUMNS

pytestmark = pytest.mark.slow

#: The data contract (docs/design.md), in the order of its table.
DESIGN_COLUMNS = [
    "campaign", "run", "t", "theta", "phi", "psi", "theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat",
    "y_theta", "y_phi", "u", "u_prev", "ctrl", "E0", "v0", "v_m", "v_A", "v_f", "v_off", "eta", "t_c",
    "noise_std", "controller", "seed", "thrust_kN", "height_m", "solve_s", "status",
]
TIMING_COLUMNS = ["solve_s"]
CAMPAIGN = "test_rnmpc_eta0"
TARGET = f"results/campaigns/{CAMPAIGN}.parquet"
#: Runs of the sharding and interruption tests: 150 of the smoke's 3 s runs, so that a shard of 50 computes for
#: seconds and the interruption lands between shards with a margin on a loaded machine.
SHARDED = {"runs": 150}
PER_SHARD = SHARDED["runs"] // 3


def job_counts(output: str) -> dict[str, int]:
    """The 'Job stats' table Snakemake prints before running (or dry-running): rule -> job count."""
    match = re.search(r"Job stats:\n.*?\n-+\s+-+\n(.*?)\n(?:total|\n)", output, flags=re.S)
    if match is None:
        return {}
    counts = {}
    for line in match.group(1).splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    return counts


def write_config(root: Path, name: str, **campaign_changes) -> str:
    """The smoke config with ``campaigns.test_rnmpc_eta0`` changed; returns its path relative to root.

    The changed campaign leaves Table II (``role: train``): with another run count it is no longer paired with
    the other test columns, which the DAG refuses for Table II campaigns.
    """
    cfg = yaml.safe_load((root / "config" / "smoke.yaml").read_text())
    cfg["campaigns"][CAMPAIGN].update({"role": "train", **campaign_changes})
    path = root / "config" / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return str(path.relative_to(root))


def without_timing(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(columns=TIMING_COLUMNS).reset_index(drop=True)


# ------------------------------------------------------------------------------------------ smoke

def test_smoke_artifacts_carry_their_checksums_and_what_they_were_flown_with(smoke_run):
    """Every table verifies (page checksums, sealed footer) and reads as pandas reads it; every shard and merged
    table records the smoke config's section hashes; every JSON artifact but weights.json carries its sha256."""
    from towkite.artifacts import read_json_checked, read_parquet_checked
    from towkite.integrity import check_sums
    from towkite.sim.dependencies import campaign_dependencies, campaign_sections
    from towkite.sim.records import read_record

    smoke = yaml.safe_load((smoke_run / "config" / "smoke.yaml").read_text())
    results = smoke_run / "results"
    tables = sorted((results / "campaigns").rglob("*.parquet"))
    assert len(tables) > len(smoke["campaigns"])
    for path in tables:
        pd.testing.assert_frame_equal(read_parquet_checked(path), pd.read_parquet(path), check_exact=True)
        name = path.parent.name if path.name.startswith("shard-") else path.stem
        want = campaign_dependencies(smoke["campaigns"][name], campaign_sections(smoke, name))
        assert read_record(path)["depends"] == want, path
    artifacts = [p for p in results.rglob("*.json") if p.name != "weights.json"]
    assert {"psat.json", "guarantee.json", "metrics.json", "report.json", "size.json"} <= {p.name for p in artifacts}
    for path in artifacts:
        read_json_checked(path, "the smoke run")
    for path in results.rglob("weights.json"):  # the network's identity: no checksum field of ours, a sidecar
        assert "sha256" not in json.loads(path.read_text())
        check_sums(path, "the smoke run", required=True)
        check_sums(path.with_name("model.pt"), "the smoke run", required=True)


def test_a_stale_shard_of_another_seed_is_refused_by_merge(smoke_run, tmp_path_factory):
    """A shard of another config (seed 8) copied into the smoke results: merge fails naming the seed, and Table II
    is left as it was."""
    import shutil

    from towkite.artifacts import read_parquet_checked, write_parquet_atomic
    from towkite.sim.dependencies import campaign_dependencies, campaign_sections
    from towkite.sim.records import RECORD_KEY, read_record

    root = tmp_path_factory.mktemp("stale_shard") / "repo"
    shutil.copytree(smoke_run, root, symlinks=True)
    smoke = yaml.safe_load((root / "config" / "smoke.yaml").read_text())
    name = "test_rnmpc_eta0"
    shard = root / "results" / "campaigns" / name / "shard-0.parquet"
    record = read_record(shard)
    other = {**smoke, "seed": 8}
    record["depends"] = campaign_dependencies(other["campaigns"][name], campaign_sections(other, name))
    frame = read_parquet_checked(shard)
    frame["thrust_kN"] += 1.0  # flown with another seed: other data
    write_parquet_atomic(frame, shard, metadata={RECORD_KEY: record})
    table2 = (root / "results" / "tables" / "table2.csv").read_bytes()
    proc = snakemake(root, "results/tables/table2.csv", "--cores", "1", "--configfile", "config/smoke.yaml",
                     check=False)
    assert proc.returncode != 0, proc.stdout[-3000:]
    assert "was flown with another `seed:` section than this config's" in proc.stdout, proc.stdout[-3000:]
    assert (root / "results" / "tables" / "table2.csv").read_bytes() == table2


def test_smoke_campaign_parquets_have_design_columns(smoke_run):
    smoke = yaml.safe_load((smoke_run / "config" / "smoke.yaml").read_text())
    t_e = smoke["sim"]["t_e"]
    merged = sorted((smoke_run / "results" / "campaigns").glob("*.parquet"))
    assert {p.stem for p in merged} == set(smoke["campaigns"])
    for path in merged:
        spec = smoke["campaigns"][path.stem]
        frame = pd.read_parquet(path)
        columns = DESIGN_COLUMNS + (list(LABEL_COLUMNS) if spec.get("label") else [])
        assert list(frame.columns) == columns, path.name
        steps = round(spec["duration"] / t_e)
        every = round(spec["t_c"] / t_e)
        assert len(frame) == spec["runs"] * steps, path.name
        assert sorted(frame["run"].unique()) == list(range(spec["runs"])), path.name
        assert int(frame["ctrl"].sum()) == spec["runs"] * len(range(0, steps, every)), path.name
        assert (frame["campaign"] == path.stem).all()
        assert frame[["theta", "phi", "psi", "u", "thrust_kN", "height_m"]].notna().all().all(), path.name
        assert (frame.loc[frame["ctrl"], "status"] != "").all(), path.name
        shards = sorted((smoke_run / "results" / "campaigns" / path.stem).glob("shard-*.parquet"))
        assert len(shards) == spec["shards"], path.name
        for shard in shards:
            assert list(pd.read_parquet(shard).columns) == columns, shard
    assert not [p for p in (smoke_run / "results").rglob("*") if ".tmp" in p.name]


# ------------------------------------------------------------------------------------------ DAG and config

def test_paper_config_dry_run_plans_the_whole_dag(tmp_path):
    """``snakemake -n`` on config/config.yaml: every rule of the workflow is planned, with one simulate job
    per shard and one merge per campaign (the one use of the paper config in the tests: a dry run)."""
    root = copy_workflow(tmp_path / "wf")
    paper = yaml.safe_load((root / "config" / "config.yaml").read_text())
    proc = snakemake(root, "-n", "--cores", "2", timeout=300)
    counts = job_counts(proc.stdout)
    assert counts, f"no job stats in the dry-run output:\n{proc.stdout[-3000:]}"
    assert counts["simulate"] == sum(c["shards"] for c in paper["campaigns"].values())
    assert counts["merge"] == len(paper["campaigns"])
    assert counts["train"] == len(paper["models"])
    listed = subprocess.run([snakemake_executable(), "--list-rules"], cwd=root, capture_output=True, text=True,
                            check=True, timeout=300).stdout  # stdout only: the rules, one a line
    rules = {m.group(1) for m in re.finditer(r"^([A-Za-z_]\w*)(?: \(.*\))?$", listed, flags=re.M)}
    assert {"simulate", "merge", "all"} <= rules, listed
    missing = rules - set(counts)
    assert not missing, f"rules not planned by the dry run: {sorted(missing)}"
    assert not (root / "results").exists() or not any((root / "results").rglob("*.parquet"))


@pytest.mark.parametrize("section, key, value, names", [
    ("nmpc", "horizon", 0, ["nmpc", "horizon"]),
    ("campaigns", "noise_std", -1, ["campaigns", CAMPAIGN, "noise_std"]),
    ("campaigns", "shards", 5, [f"campaigns.{CAMPAIGN}.shards"]),  # a cross-key check (shards > runs)
])
def test_out_of_range_config_fails_dry_run_naming_the_key(tmp_path, section, key, value, names):
    root = copy_workflow(tmp_path / "wf")
    cfg = yaml.safe_load((root / "config" / "smoke.yaml").read_text())
    if section == "campaigns":
        cfg["campaigns"][CAMPAIGN][key] = value
    else:
        cfg[section][key] = value
    (root / "config" / "bad.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    proc = snakemake(root, "-n", "--configfile", "config/bad.yaml", check=False, timeout=300)
    assert proc.returncode != 0, f"the dry run accepted {section}.{key} = {value}"
    for name in names:
        assert name in proc.stdout, f"error does not name {name!r}:\n{proc.stdout[-3000:]}"


# ------------------------------------------------------------------------------------------ shards

def _run_campaign(root: Path, config: str, cores: int = 2) -> subprocess.CompletedProcess:
    # the target goes first: --configfile takes every following word as a config file
    return snakemake(root, TARGET, "--cores", str(cores), "--configfile", config, timeout=600)


@pytest.fixture(scope="module")
def one_shard(tmp_path_factory) -> pd.DataFrame:
    """The smoke's test_rnmpc_eta0 with :data:`SHARDED` runs in 1 shard (simulate + merge of that campaign only)."""
    root = copy_workflow(tmp_path_factory.mktemp("one_shard"))
    proc = _run_campaign(root, write_config(root, "one", **SHARDED, shards=1))
    assert job_counts(proc.stdout).get("simulate") == 1
    return pd.read_parquet(root / TARGET)


@pytest.fixture(scope="module")
def three_shards(tmp_path_factory) -> tuple[Path, pd.DataFrame]:
    root = copy_workflow(tmp_path_factory.mktemp("three_shards"))
    proc = _run_campaign(root, write_config(root, "three", **SHARDED, shards=3))
    assert job_counts(proc.stdout).get("simulate") == 3
    return root, pd.read_parquet(root / TARGET)


def test_same_campaign_in_1_and_3_shards_gives_identical_runs(one_shard, three_shards):
    root, merged3 = three_shards
    assert list(one_shard.columns) == DESIGN_COLUMNS and len(one_shard) == SHARDED["runs"] * 60
    pd.testing.assert_frame_equal(without_timing(one_shard), without_timing(merged3), check_exact=True)
    for shard in range(3):  # each shard holds exactly its runs
        part = pd.read_parquet(root / f"results/campaigns/{CAMPAIGN}/shard-{shard}.parquet")
        assert part["run"].unique().tolist() == list(range(shard * PER_SHARD, (shard + 1) * PER_SHARD))


def test_runs_do_not_depend_on_the_campaign_size(one_shard, smoke_run):
    """Runs 0 and 1 of the 150-run campaign equal the smoke's 2-run, 2-shard campaign (same draw set)."""
    smoke = pd.read_parquet(smoke_run / TARGET)
    pd.testing.assert_frame_equal(without_timing(one_shard[one_shard["run"] < 2]), without_timing(smoke),
                                  check_exact=True)


# ------------------------------------------------------------------------------------------ interruption

def _shard_files(root: Path) -> dict[str, int]:
    folder = root / "results" / "campaigns" / CAMPAIGN
    return {p.name: p.stat().st_mtime_ns for p in sorted(folder.glob("shard-*.parquet"))} if folder.exists() else {}


def _flagged_incomplete(root: Path) -> set[str]:
    """Outputs Snakemake marked incomplete (.snakemake/incomplete/<base64 of the path>): it reruns those."""
    folder = root / ".snakemake" / "incomplete"
    names = set()
    for marker in folder.glob("*") if folder.exists() else []:
        try:
            names.add(Path(base64.b64decode(marker.name).decode()).name)
        except ValueError:
            continue
    return names


def _assert_no_half_written_files(root: Path) -> None:
    results = root / "results"
    leftovers = [str(p) for p in results.rglob("*") if ".tmp" in p.name]
    assert not leftovers, f"temporary files left behind: {leftovers}"
    for path in results.rglob("*.parquet"):
        pd.read_parquet(path)  # raises on a truncated file


ALL_SHARDS = {f"shard-{i}.parquet" for i in range(3)}


@pytest.mark.parametrize("moment", ["first_job_finished", "first_file_appeared"])
def test_interrupted_run_resumes_with_only_the_missing_shards(tmp_path, one_shard, moment):
    """SIGINT (as Ctrl-C: the whole process group) midway through a 3-shard campaign, then rerun.

    ``first_job_finished``: SIGINT once Snakemake reports the first job done ("1 of 4 steps"); that shard
    must survive and not be recomputed. ``first_file_appeared``: SIGINT the moment the first shard file
    exists — the atomic write has happened but the job's process may still be exiting, so Snakemake may
    count the job as interrupted and flag its (complete) output incomplete; it then recomputes it, which is
    correct. In both cases: exactly the shards Snakemake does not hold as complete are recomputed (the
    others keep their mtime), no temporary or unreadable Parquet remains, and the merged table equals the
    uninterrupted run's (timing column solve_s aside).
    """
    root = copy_workflow(tmp_path / "wf")
    config = write_config(root, "three", **SHARDED, shards=3)
    log_path = root / "interrupted.log"
    log = log_path.open("w")
    proc = subprocess.Popen(
        [snakemake_executable(), TARGET, "--cores", "1", "--configfile", config],
        cwd=root, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        # Ctrl-C's default action even when the test runner was started with SIGINT ignored (a background job
        # of a non-interactive shell, nohup): an inherited SIG_IGN would make Snakemake deaf to the interruption
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )

    def reached() -> bool:
        if moment == "first_file_appeared":
            return bool(_shard_files(root))
        return re.search(r"^1 of \d+ steps", log_path.read_text(), flags=re.M) is not None

    try:
        deadline = time.monotonic() + 300
        while not reached() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert reached(), f"the first shard was not done before the run ended or timed out:\n{log_path.read_text()}"
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    output = log_path.read_text()
    assert proc.returncode != 0, f"snakemake was not interrupted:\n{output[-3000:]}"
    before = _shard_files(root)
    kept = set(before) - _flagged_incomplete(root)
    assert len(before) < 3, f"the interruption was not midway: shards present {sorted(before)}"
    if moment == "first_job_finished":
        assert len(kept) >= 1, f"no finished shard survived the interruption: {sorted(before)}"
    assert not (root / TARGET).exists()
    _assert_no_half_written_files(root)

    to_compute = ALL_SHARDS - kept
    rerun = snakemake(root, TARGET, "--cores", "1", "--configfile", config, timeout=600)
    # Snakemake's plan (the job stats it prints first) holds exactly the shards to compute and the merge
    assert job_counts(rerun.stdout) == {"simulate": len(to_compute), "merge": 1}, rerun.stdout[-3000:]
    planned = set(re.findall(rf"output: results/campaigns/{CAMPAIGN}/(shard-\d+\.parquet)", rerun.stdout))
    assert planned == to_compute, rerun.stdout[-3000:]
    after = _shard_files(root)
    assert set(after) == ALL_SHARDS
    for name in kept:
        assert after[name] == before[name], f"{name} was recomputed although it was complete"
    _assert_no_half_written_files(root)
    assert not _flagged_incomplete(root)
    pd.testing.assert_frame_equal(without_timing(pd.read_parquet(root / TARGET)), without_timing(one_shard),
                                  check_exact=True)


# ------------------------------------------------------------------------------------------ atomic artifacts

def test_failed_parquet_write_leaves_old_file_and_no_temporary(tmp_path, monkeypatch):
    """A write that dies half-way (here: after 100 bytes) keeps the previous artifact and no .tmp file."""
    from towkite.artifacts import write_parquet_atomic

    target = tmp_path / "campaigns" / "c" / "shard-0.parquet"
    old = pd.DataFrame({"a": [1, 2, 3]})
    write_parquet_atomic(old, target)

    def dying_write_table(table, path, *args, **kwargs):
        Path(path).write_bytes(b"PAR1" + b"\0" * 96)
        raise KeyboardInterrupt  # what SIGINT raises inside the job

    import pyarrow.parquet

    monkeypatch.setattr(pyarrow.parquet, "write_table", dying_write_table)
    with pytest.raises(KeyboardInterrupt):
        write_parquet_atomic(pd.DataFrame({"a": [9]}), target)
    monkeypatch.undo()
    pd.testing.assert_frame_equal(pd.read_parquet(target), old)
    assert sorted(p.name for p in target.parent.iterdir()) == ["shard-0.parquet"]


def test_corrupt_parquet_is_named_with_its_rule(tmp_path):
    from towkite.artifacts import read_parquet_checked, write_parquet_atomic

    bad = tmp_path / "shard-1.parquet"
    bad.write_bytes(b"PAR1 truncated")
    with pytest.raises(ValueError, match=r"shard-1\.parquet.*rule 'simulate'"):
        read_parquet_checked(bad, rule="simulate")
    with pytest.raises(FileNotFoundError, match="shard-7.parquet"):
        read_parquet_checked(tmp_path / "shard-7.parquet", rule="simulate")
    good = tmp_path / "table.parquet"
    write_parquet_atomic(pd.DataFrame({"run": [0, 1], "eta": [1.0, 2.0], "height_m": [99.0, 120.0]}), good)
    assert list(read_parquet_checked(good, columns=("run", "height_m")).columns) == ["run", "height_m"]
    with pytest.raises(ValueError, match=r"table\.parquet has no column u_label; .* rule 'merge'"):
        read_parquet_checked(good, columns=("run", "u_label"))


def test_smoke_table2_equals_a_recomputation_from_the_campaign_parquets(smoke_run):
    """Every Table II number of the smoke run, recomputed here from the merged campaign tables."""
    smoke = yaml.safe_load((smoke_run / "config" / "smoke.yaml").read_text())
    h_min = smoke["kite"]["h_min"]
    table = pd.read_csv(smoke_run / "results" / "tables" / "table2.csv")
    tests = {n for n, c in smoke["campaigns"].items() if c.get("role", "test") == "test"}
    assert set(table["campaign"]) == tests
    eta0 = {n for n in tests if smoke["campaigns"][n]["eta"] == 0.0}
    assert {"test_rnmpc_eta0", "nn_eta0_tc150", "nn_eta0_tc100", "nn_eta0_tc50"} <= eta0
    for row in table.itertuples():
        frame = pd.read_parquet(smoke_run / "results" / "campaigns" / f"{row.campaign}.parquet")
        violation = np.maximum(0.0, h_min - frame["height_m"].to_numpy())
        assert row.thrust_avg_kN == pytest.approx(frame["thrust_kN"].mean(), rel=1e-12, abs=1e-12), row.campaign
        assert row.violation_avg_m == pytest.approx(violation.mean(), rel=1e-12, abs=1e-12), row.campaign
        assert row.violation_max_m == pytest.approx(violation.max(), rel=1e-12, abs=1e-12), row.campaign
        assert row.runs == frame["run"].nunique() == smoke["campaigns"][row.campaign]["runs"]
        assert row.t_c_ms == round(1e3 * smoke["campaigns"][row.campaign]["t_c"])


def test_smoke_certification_stages_run_end_to_end(smoke_run):
    """The certification stages at smoke size: the aggregation campaigns carry the NMPC's label at every controller
    row, the aggregated networks start from the previous step, every validation step and certificate is in
    guarantee.json with its claim (all certificates fail: a handful of runs cannot show 0.99; the thrust claim counts
    its pairing's runs), and psat.json holds both rules."""
    smoke = yaml.safe_load((smoke_run / "config" / "smoke.yaml").read_text())
    results = smoke_run / "results"
    for name in ("dagger_1", "dagger_2"):
        frame = pd.read_parquet(results / "campaigns" / f"{name}.parquet")
        ctrl = frame[frame["ctrl"]]
        assert np.isfinite(ctrl["u_label"]).all() and (ctrl["label_status"] != "").all()
        assert frame.loc[~frame["ctrl"], "u_label"].isna().all()
        assert not np.allclose(ctrl["u_label"], ctrl["u"])  # the NMPC's answer, not the network's
    for model, init in (("nn_eta_d1", "nn_eta"), ("nn_eta_d2", "nn_eta_d1")):
        log = (results / "logs" / "train" / f"{model}.log").read_text()
        assert f"starting from results/models/{init}/model.pt" in log
        metrics = json.loads((results / "models" / model / "metrics.json").read_text())
        runs = sum(smoke["campaigns"][c]["runs"] for c in smoke["models"][model]["campaign"])
        assert metrics["n_train_runs"] + metrics["n_val_runs"] == runs
    psat = json.loads((results / "verification" / "psat.json").read_text())
    assert psat["rule"] == "certified" and psat["eta"] == psat["eta_certified"]
    assert {"eta_paper", "certified"} <= set(psat)
    guarantee = json.loads((results / "verification" / "guarantee.json").read_text())
    certs = {c["name"]: c for c in guarantee["certificates"]}
    assert set(certs) == set(smoke["verification"]["certificates"])
    for name, cert in certs.items():
        entry = smoke["verification"]["certificates"][name]
        campaign = smoke["campaigns"][entry["campaign"]]
        counted = smoke["campaigns"][entry.get("reference") or entry["campaign"]]["runs"]  # a thrust claim's pairing
        assert (cert["runs"], cert["draw_set"], cert["source"]) == (counted, campaign["draw_set"], campaign["source"])
        assert (cert["claim"], cert["reference"]) == (entry.get("claim", ""), entry.get("reference"))
        assert cert["eta"] == psat["eta"] and cert["passed"] is False
    assert {c["source"] for c in certs.values()} == {"host", "hil", "native"}
    assert certs["native_thrust"]["runs"] == 2 < certs["native"]["runs"] == 4
    assert [p["campaign"] for p in guarantee["progress"]] == ["val_nn_eta", "val_nn_eta_d1", "val_nn_eta_d2",
                                                              "val_native_nn_eta_d2", "val_native_nnq_eta_d2"]
    assert (results / "figures" / "dips.png").read_bytes() == (results / "verification" / "dips.png").read_bytes()

"""The SLURM profile on a real SLURM: the smoke pipeline through ``profiles/slurm`` equals the local run.

A single-node cluster on this host (``.ci/slurm up``: slurmctld and slurmd, no accounting) runs, with
``--profile profiles/slurm``, the part of the smoke DAG that holds every kind of job the profile gives its own
resources or threads, and each kind of campaign: the RNMPC campaigns ``train_eta0`` and ``eta_sweep``, the training
of ``nn_eta0``, its ONNX, C, firmware and timing, ``fit_psat``, and the network campaigns ``nn_eta0_tc150`` (host)
and ``hil_nn_eta0_tc150`` (QEMU). Every job but the profile's local rules is an ``sbatch`` job. (The whole smoke DAG
would be 56 sbatch jobs, each paying a Snakemake start inside its allocation: 11 minutes here, for no rule that this
part lacks a kind of.) The test checks that the jobs went through SLURM (one submission per simulate shard, each a
job that slurmctld lists as COMPLETED, each with its SLURM log) and that the results equal the local smoke run's
(``smoke_run`` in conftest.py): the campaign tables up to the ``solve_s`` timing column, and psat.json, the
network's weights.json and model.onnx, and the firmware image byte for byte.

The cluster: one already answering ``sinfo`` is used as it is; otherwise the test starts one with
``.ci/slurm up`` and stops it again with ``.ci/slurm down``. Without slurm-wlm installed the test skips,
except in CI (``CI=true``), where ``.ci/slurm up`` installs it and any failure fails the test.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
import yaml

from conftest import REPO, copy_workflow

pytestmark = pytest.mark.slow

IN_CI = os.environ.get("CI", "").strip().lower() in {"1", "true", "yes"}
SLURM_SCRIPT = REPO / ".ci" / "slurm"
#: What a cluster without accounting (no slurmdbd, so no `sacct` records) needs on top of the profile:
#: job states from `squeue`, and status checks every 2 s once a job finishes (the plugin's default, 40 s,
#: would dominate the run of seconds-long smoke jobs). The SLURM logs of successful jobs are kept for the checks.
SINGLE_NODE_ARGS = (
    "--slurm-status-command", "squeue",
    "--slurm-init-seconds-before-status-checks", "2",
    "--slurm-keep-successful-logs",
)
SLURM_TIMEOUT_S = 1200
#: The campaigns the SLURM run makes (with what they need), and the artifacts that must be byte-identical to the
#: local run's, relative to the workflow root.
CAMPAIGNS = ("train_eta0", "eta_sweep", "nn_eta0_tc150", "hil_nn_eta0_tc150")
BYTE_IDENTICAL = (
    "results/verification/psat.json",
    "results/models/nn_eta0/weights.json",
    "results/models/nn_eta0/model.onnx",
    "results/firmware/nn_eta0/firmware_semihost.elf",
)
#: What the SLURM run is asked for: the campaigns, the artifacts above and the firmware's timing.
TARGETS = (*(f"results/campaigns/{name}.parquet" for name in CAMPAIGNS), *BYTE_IDENTICAL,
           "results/firmware/nn_eta0/timing.json")
#: Wall-time columns (the labelling NMPC's only in labelled campaigns).
TIMING_COLUMNS = ["solve_s", "label_solve_s"]


def _unavailable(reason: str) -> None:
    """Skip locally; fail in CI, where the SLURM test must always run."""
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: the SLURM test must run here)")
    pytest.skip(reason)


def _slurm_script(command: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SLURM_SCRIPT), command], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=600)


@pytest.fixture(scope="module")
def slurm_cluster():
    """A running single-node cluster for the module; stopped afterwards when this fixture started it."""
    if importlib.util.find_spec("snakemake_executor_plugin_slurm") is None:
        _unavailable("snakemake-executor-plugin-slurm is not installed (pip install -e '.[cluster]')")
    if shutil.which("sinfo") is None and not IN_CI:
        pytest.skip("slurm-wlm is not installed: `bash .ci/slurm up` installs it (apt-get) and starts a "
                    "single-node cluster")
    if _slurm_script("status").returncode == 0:
        yield
        return
    up = _slurm_script("up")
    if up.returncode != 0:
        pytest.fail(f"`.ci/slurm up` failed (exit {up.returncode}):\n{up.stdout[-4000:]}")
    try:
        yield
    finally:
        down = _slurm_script("down")
        assert down.returncode == 0, f"`.ci/slurm down` failed (exit {down.returncode}):\n{down.stdout[-4000:]}"


@pytest.fixture(scope="module")
def slurm_run(slurm_cluster, tmp_path_factory, run_snakemake):
    """A workflow copy where the smoke DAG ran with ``--profile profiles/slurm``; returns (root, output)."""
    root = copy_workflow(tmp_path_factory.mktemp("slurm_run"))
    proc = run_snakemake(root, "--profile", "profiles/slurm", "--configfile", "config/smoke.yaml",
                         *SINGLE_NODE_ARGS, *TARGETS, timeout=SLURM_TIMEOUT_S)
    (root / "slurm.log").write_text(proc.stdout, encoding="utf-8")
    return root, proc.stdout


def _smoke_config(root: Path) -> dict:
    return yaml.safe_load((root / "config" / "smoke.yaml").read_text())


def _submissions(output: str) -> dict[str, Path]:
    """SLURM job id -> its SLURM log, from the executor's "Job N has been submitted ..." lines."""
    found = re.findall(r"Job \d+ has been submitted with SLURM jobid (\d+) \(log: (.+?)\)\.$", output, re.M)
    return {jobid: Path(log) for jobid, log in found}


def test_every_simulate_shard_is_a_completed_slurm_job(slurm_run):
    root, output = slurm_run
    run_id = re.search(r"^SLURM run ID: (\S+)$", output, re.M)
    assert run_id, f"no 'SLURM run ID' in the Snakemake output:\n{output[-3000:]}"
    submitted = _submissions(output)
    campaigns = _smoke_config(root)["campaigns"]
    shards = {(name, str(i)) for name in CAMPAIGNS for i in range(campaigns[name]["shards"])}
    simulate_logs = {jobid: log for jobid, log in submitted.items() if log.parent.parent.name == "rule_simulate"}
    assert len(simulate_logs) == len(shards), (len(simulate_logs), len(shards))
    seen = set()
    for jobid, log in simulate_logs.items():
        assert log.name == f"{jobid}.log" and log.is_file(), f"SLURM log {log} of job {jobid} missing"
        text = log.read_text(encoding="utf-8")
        match = re.search(r"wildcards: campaign=(\S+), shard=(\d+)", text)
        assert match and "rule simulate:" in text, f"{log} is not the log of a simulate job:\n{text[-2000:]}"
        seen.add(match.groups())
    assert seen == shards
    # slurmctld's own records of the run (squeue lists finished jobs for MinJobAge, set by .ci/slurm)
    squeue = subprocess.run(["squeue", "--states=all", "--noheader", "--name", run_id.group(1), "--format=%i|%T"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=60)
    assert squeue.returncode == 0, squeue.stdout
    states = dict(line.split("|") for line in squeue.stdout.split())
    assert set(submitted) <= set(states), (f"jobs unknown to slurmctld: {set(submitted) - set(states)} (a MinJobAge "
                                           "in slurm.conf shorter than the run? .ci/slurm sets 3600 s)")
    assert {states[j] for j in submitted} == {"COMPLETED"}, states


def test_slurm_results_equal_the_local_run(slurm_run, smoke_run):
    root, _ = slurm_run
    for campaign in CAMPAIGNS:
        rel = f"results/campaigns/{campaign}.parquet"
        ours, local = pd.read_parquet(root / rel), pd.read_parquet(smoke_run / rel)
        pd.testing.assert_frame_equal(ours.drop(columns=TIMING_COLUMNS, errors="ignore"),
                                      local.drop(columns=TIMING_COLUMNS, errors="ignore"),
                                      check_exact=True, obj=rel)
    for rel in BYTE_IDENTICAL:
        assert (root / rel).read_bytes() == (smoke_run / rel).read_bytes(), f"{rel} differs from the local run"

"""Snakemake profiles: the local default keeps `--cores 2`; the SLURM profile parses and plans.

tests/test_slurm.py runs the SLURM profile on a real (single-node) cluster.
"""

from __future__ import annotations

import importlib.util
import re

import pytest
import yaml

from conftest import REPO


def test_profiles_are_yaml_with_the_expected_keys():
    default = yaml.safe_load((REPO / "profiles" / "default" / "config.yaml").read_text())
    assert default["cores"] == 2
    slurm = yaml.safe_load((REPO / "profiles" / "slurm" / "config.yaml").read_text())
    assert slurm["executor"] == "slurm"
    assert slurm["set-threads"]["simulate"] == 1
    assert {"runtime", "mem_mb"} <= set(slurm["set-resources"]["simulate"])


def test_slurm_profile_leaves_the_site_settings_out():
    """No account or partition (the cluster's default partition is used), and no empty slurm_extra: the
    plugin appends slurm_extra to the sbatch line verbatim, and sbatch takes a quoted '' for a script name."""
    slurm = yaml.safe_load((REPO / "profiles" / "slurm" / "config.yaml").read_text())
    resources = [slurm["default-resources"], *slurm["set-resources"].values()]
    for keys in resources:
        assert not {"slurm_account", "slurm_partition"} & set(keys), keys
        assert str(keys.get("slurm_extra", "x")).strip("'\" ") != "", keys


@pytest.mark.slow
def test_default_profile_plans(workflow_copy, run_snakemake):
    wf = workflow_copy("prof_default")
    proc = run_snakemake(wf, "-n", "--profile", "profiles/default", "--configfile", "config/smoke.yaml")
    assert re.search(r"^simulate\s+\d+", proc.stdout, re.M), proc.stdout[-2000:]
    assert re.search(r"^report\s+1", proc.stdout, re.M)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("snakemake_executor_plugin_slurm") is None,
                    reason="snakemake-executor-plugin-slurm is not installed (pip install .[cluster])")
def test_slurm_profile_plans(workflow_copy, run_snakemake):
    wf = workflow_copy("prof_slurm")
    proc = run_snakemake(wf, "-n", "--profile", "profiles/slurm", "--configfile", "config/smoke.yaml")
    cfg = yaml.safe_load((wf / "config" / "smoke.yaml").read_text())
    m = re.search(r"^simulate\s+(\d+)", proc.stdout, re.M)
    assert m, proc.stdout[-3000:]
    # every shard is its own job
    assert int(m.group(1)) == sum(c["shards"] for c in cfg["campaigns"].values())

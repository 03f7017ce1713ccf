"""Native campaigns (``source: native``) and their equality proof (towkite.verify.equality): the smoke pipeline flies
a float and a Q15 native campaign and proves each against the images under QEMU; a native table that differs in one
value fails the proof naming the run, the step and the column; what a native campaign may be and needs is checked."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from towkite.artifacts import read_parquet_checked, write_json_atomic
from towkite.campaign import CampaignSpec, simulate_shard
from towkite.config_yaml import load_config_file
from towkite.verify.backoff import read_backoff
from towkite.verify.equality import EqualityError, prove_equality

#: The smoke config's native campaigns: the deployed network, float and Q15.
NATIVE = ("val_native_nn_eta_d2", "val_native_nnq_eta_d2")


@pytest.fixture(scope="module")
def smoke_config(smoke_run):
    return load_config_file(smoke_run / "config" / "smoke.yaml")


def _images(smoke_run, spec):
    network = "firmware_q" if spec["controller"] == "nnq" else "firmware"
    folder = smoke_run / "results" / "firmware" / spec["model"]
    return {"semihost": folder / f"{network}_semihost.elf", "uart": folder / f"{network}.elf"}


@pytest.mark.parametrize("campaign", NATIVE)
def test_the_smoke_pipeline_proves_each_native_campaign_against_both_images(smoke_run, smoke_config, campaign):
    spec = smoke_config["campaigns"][campaign]
    assert spec["source"] == "native"
    proof = json.loads((smoke_run / "results" / "verification" / "equality" / f"{campaign}.json").read_text())
    equality = smoke_config["firmware"]["equality"]
    steps = round(spec["duration"] / smoke_config["sim"]["t_e"])
    assert proof["equal"] is True and proof["campaign"] == campaign
    assert proof["runs"] == {"semihost": min(spec["runs"], equality["runs"]),
                             "uart": min(spec["runs"], equality["uart_runs"])}
    assert proof["rows"] == {link: runs * steps for link, runs in proof["runs"].items()}
    table = read_parquet_checked(smoke_run / "results" / "campaigns" / f"{campaign}.parquet")
    assert table["run"].nunique() == spec["runs"]
    assert (table["controller"] == f"{spec['controller']}:{spec['model']}").all()


def test_a_native_table_that_differs_in_one_bit_fails_the_proof_naming_the_run_step_and_column(smoke_run,
                                                                                                smoke_config):
    campaign = NATIVE[0]
    spec = smoke_config["campaigns"][campaign]
    table = read_parquet_checked(smoke_run / "results" / "campaigns" / f"{campaign}.parquet")
    backoff = read_backoff(smoke_run / "results" / "verification" / "psat.json")
    changed = table.copy()
    row = 7  # run 0, step 7
    changed.loc[row, "u"] = np.nextafter(changed.loc[row, "u"], np.inf)
    config = {**smoke_config, "campaigns": {campaign: spec}}
    differs = r"semihost image under QEMU differ at run 0, step 7, t = .* s \(row 7\): u "
    with pytest.raises(EqualityError, match=differs):
        prove_equality(config, campaign, changed, _images(smoke_run, spec), {"semihost": 1, "uart": 0}, backoff)
    proof = prove_equality(config, campaign, table, _images(smoke_run, spec), {"semihost": 1, "uart": 0}, backoff)
    assert proof["rows"] == {"semihost": round(spec["duration"] / smoke_config["sim"]["t_e"]), "uart": 0}


def test_a_proof_is_only_for_a_native_campaign_and_within_its_runs(smoke_run, smoke_config):
    hil = "cert_hil"
    spec = smoke_config["campaigns"][hil]
    with pytest.raises(ValueError, match="has source: hil; only a native campaign has one"):
        prove_equality({**smoke_config, "campaigns": {hil: spec}}, hil, None, _images(smoke_run, spec), {})
    native = smoke_config["campaigns"][NATIVE[0]]
    with pytest.raises(ValueError, match=r"4 runs on the uart link; give 0 to 3 \(firmware.equality\)"):
        prove_equality({**smoke_config, "campaigns": {NATIVE[0]: native}}, NATIVE[0], None, {}, {"uart": 4})


def test_what_a_native_campaign_may_fly_and_what_its_shard_needs():
    base = {"eta": 0.0, "t_c": 0.15, "noise_std": 0.01, "runs": 2, "duration": 3.0, "draw_set": "v", "shards": 1,
            "role": "validation", "source": "native"}
    assert CampaignSpec.from_config("q", {**base, "controller": "nnq", "model": "m"}).source == "native"
    with pytest.raises(ValueError, match="the NMPC runs on the host only"):
        CampaignSpec.from_config("r", {**base, "controller": "rnmpc"})
    with pytest.raises(ValueError, match="only a host network campaign"):
        CampaignSpec.from_config("l", {**base, "controller": "nn", "model": "m", "label": "rnmpc"})
    assert CampaignSpec.from_config("c", {**base, "controller": "nn", "model": "m", "role": "certificate"}).role \
        == "certificate"
    with pytest.raises(ValueError, match="a native campaign is a validation or a certificate"):
        CampaignSpec.from_config("t", {**base, "controller": "nn", "model": "m", "role": "test"})
    with pytest.raises(ValueError, match="a pairing campaign is the robust NMPC"):
        CampaignSpec.from_config("p", {**base, "controller": "nn", "model": "m", "role": "pairing", "source": "host"})
    with pytest.raises(ValueError, match="fixed-point network .* set source: hil or native"):
        CampaignSpec.from_config("h", {**base, "controller": "nnq", "model": "m", "source": "host"})
    config = {"campaigns": {"n": {**base, "controller": "nn", "model": "m"}}}
    with pytest.raises(ValueError, match=r"no firmware sources and generated C were given \(native="):
        simulate_shard(config, "n", 0)


def test_the_guarantee_reads_the_equality_proofs(smoke_copy, run_snakemake):
    out = run_snakemake(smoke_copy, "results/verification/guarantee.json", "-n", "--cores", "1", "--configfile",
                        "config/smoke.yaml", "--forcerun", "guarantee").stdout
    block = out[out.index("rule guarantee:"):]
    inputs = re.search(r"^\s+input: (.*)$", block, re.M).group(1).split(", ")
    assert {f"results/verification/equality/{c}.json" for c in NATIVE} <= set(inputs)


def test_a_proof_that_proves_nothing_stops_the_certification(smoke_copy, run_snakemake):
    path = smoke_copy / "results" / "verification" / "equality" / f"{NATIVE[0]}.json"
    proof = json.loads(path.read_text())
    proof.pop("sha256")
    write_json_atomic({**proof, "equal": False}, path)
    out = run_snakemake(smoke_copy, "results/verification/guarantee.json", "--cores", "1", "--configfile",
                        "config/smoke.yaml", "--forcerun", "guarantee", check=False)
    assert out.returncode != 0, out.stdout[-3000:]
    assert "proves nothing for a campaign of this certification" in out.stdout, out.stdout[-3000:]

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
from towkite.verify.equality import EqualityError, prove_equality, proving_campaigns

#: The smoke config's native campaigns with a proof of their own: the float certificate's and the Q15 validation's
#: (no certificate flies the Q15 build); the float validation stands on the certificate's proof.
NATIVE = ("cert_native", "val_native_nnq_eta_d2")
#: A native campaign that stands on another's proof (the same computation), and that one.
SHARED = ("val_native_nn_eta_d2", "cert_native")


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
    native = smoke_config["campaigns"][NATIVE[1]]
    with pytest.raises(ValueError, match=r"4 runs on the uart link; give 0 to 3 \(firmware.equality\)"):
        prove_equality({**smoke_config, "campaigns": {NATIVE[1]: native}}, NATIVE[1], None, {}, {"uart": 4})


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
    proofs = {i for i in inputs if i.startswith("results/verification/equality/")}
    assert proofs == {f"results/verification/equality/{c}.json" for c in NATIVE}


def test_a_validation_flying_a_certificates_computation_stands_on_its_proof(smoke_run, smoke_config):
    """The float validation flies the certificate's network, build, t_c, noise and run length: it has no proof of its
    own, and guarantee.json names the one it stands on; the Q15 validation, which no certificate flies, has its own."""
    equality = smoke_run / "results" / "verification" / "equality"
    assert sorted(p.stem for p in equality.glob("*.json")) == sorted(NATIVE)
    guarantee = json.loads((smoke_run / "results" / "verification" / "guarantee.json").read_text())
    assert guarantee["equality_proofs"] == {"cert_native": "cert_native", SHARED[0]: SHARED[1],
                                            "val_native_nnq_eta_d2": "val_native_nnq_eta_d2"}


def test_which_proof_a_native_campaign_stands_on():
    base = {"eta": "backoff", "t_c": 0.15, "noise_std": 0.01, "runs": 20, "duration": 70.0, "shards": 1,
            "source": "native", "controller": "nn", "model": "m"}
    specs = {"cert_a": {**base, "draw_set": "a", "role": "certificate"},
             "cert_b": {**base, "draw_set": "b", "role": "certificate", "runs": 5},
             "val": {**base, "draw_set": "v", "role": "validation", "runs": 200, "eta": 3.0},
             "val_q": {**base, "draw_set": "v", "role": "validation", "controller": "nnq"},
             "val_100": {**base, "draw_set": "v", "role": "validation", "t_c": 0.1},
             "val_other": {**base, "draw_set": "v", "role": "validation", "model": "n"},
             "host": {**base, "draw_set": "h", "role": "validation", "source": "host"}}
    campaigns = {name: CampaignSpec.from_config(name, spec) for name, spec in specs.items()}
    assert proving_campaigns(campaigns, ["cert_a", "cert_b"]) == {
        "cert_a": "cert_a", "cert_b": "cert_b", "val": "cert_a", "val_q": "val_q", "val_100": "val_100",
        "val_other": "val_other"}
    assert proving_campaigns(campaigns, [])["val"] == "val"


def test_a_proof_that_proves_nothing_stops_the_certification(smoke_copy, run_snakemake):
    path = smoke_copy / "results" / "verification" / "equality" / f"{NATIVE[0]}.json"
    proof = json.loads(path.read_text())
    proof.pop("sha256")
    write_json_atomic({**proof, "equal": False}, path)
    out = run_snakemake(smoke_copy, "results/verification/guarantee.json", "--cores", "1", "--configfile",
                        "config/smoke.yaml", "--forcerun", "guarantee", check=False)
    assert out.returncode != 0, out.stdout[-3000:]
    assert "proves nothing for a campaign of this certification" in out.stdout, out.stdout[-3000:]

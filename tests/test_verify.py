"""Tests of towkite.verify: labels, η_sat / backoff, p_sat curves, psat.json, read_backoff, the rules."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import REPO
from ledgers import ledger_text, registration_row, result_row
from towkite.artifacts import write_parquet_atomic
from towkite.integrity import sealed_json_text
from towkite.sim.dependencies import campaign_dependencies, campaign_sections
from towkite.sim.records import RECORD_KEY, campaign_record, file_sha256
from towkite.verify.backoff import compute_backoff, read_backoff, round_up_to_grid
from towkite.verify.labels import label_runs
from towkite.verify.psat import build_psat_report, eta_curve_grid, fit_psat_curves, fit_psat_from_files, plot_psat
from towkite.verify.settings import VerificationSettings

#: The paper config's verification section: every key present, as the schema requires.
PAPER_VERIFICATION = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["verification"]

T_E = 0.05


def make_sweep(etas, violate, duration=40.0, dip_at=10.0, dip_depth=5.0, late_dip=None, h0=120.0):
    """Synthetic η-sweep rows: height h0 with a dip to h_min − dip_depth at ``dip_at`` for violating runs.

    ``late_dip`` (s): every run also dips below h_min there (outside a shorter window).
    """
    n = int(round(duration / T_E))
    t = np.arange(n) * T_E
    frames = []
    for run, (eta, bad) in enumerate(zip(etas, violate)):
        h = h0 + 5.0 * np.sin(2 * np.pi * t / 26.0)
        if bad:
            h = np.where(np.abs(t - dip_at) < 0.5, 100.0 - dip_depth, h)
        if late_dip is not None:
            h = np.where(np.abs(t - late_dip) < 0.3, 90.0, h)
        frames.append(pd.DataFrame({"campaign": "eta_sweep", "run": run, "t": t, "height_m": h,
                                    "eta": float(eta), "status": "ok", "controller": "rnmpc",
                                    "t_c": 0.15, "noise_std": 0.01}))
    return pd.concat(frames, ignore_index=True)


def threshold_etas(n=100, seed=3):
    etas = np.random.default_rng(seed).uniform(0.0, 10.0, n)
    etas = np.where((etas > 3.6) & (etas < 3.8), etas + 0.5, etas)
    etas[0] = 3.69  # the largest violating η is known exactly
    return etas


def settings(**kw):
    """The paper config's p_sat settings; the paper's rule unless ``rule`` says otherwise."""
    return VerificationSettings.from_config({**PAPER_VERIFICATION, "rule": "paper", **kw}).psat_params()


# ------------------------------------------------------------------------------------------- labels
def test_labels_window_and_robustness():
    df = make_sweep([1.0, 2.0, 3.0], [True, False, False], duration=40.0, dip_at=10.0, late_dip=35.0)
    lab = label_runs(df, h_min=100.0, window_s=30.0, t_e=T_E)
    assert list(lab.columns[:4]) == ["run", "eta", "gamma", "robustness"]
    assert list(lab["gamma"]) == [-1, 1, 1]  # the dip at 35 s is outside [0, 30)
    assert lab["robustness"].iloc[0] == pytest.approx(-5.0)
    assert (lab["robustness"].iloc[1:] > 0).all()
    assert (lab["n_rows"] == 600).all()
    whole = label_runs(df, h_min=100.0, window_s=None, t_e=T_E, n_steps=800)
    assert list(whole["gamma"]) == [-1, -1, -1]
    assert whole["robustness"].iloc[1] == pytest.approx(-10.0)


def test_whole_run_labels_need_the_configured_length():
    """With window_s=None the run length comes from the config (n_steps), never from the rows: a truncated run
    (here: cut before its late violation) is an error naming the campaign and the run."""
    df = make_sweep([1.0, 2.0, 3.0], [False, False, False], duration=40.0, late_dip=35.0)
    cut = df[~((df["run"] == 1) & (df["t"] >= 30.0))]
    with pytest.raises(ValueError, match=r"campaign 'g_nn', run 1: 600 rows .* 800 steps .* truncated"):
        label_runs(cut, h_min=100.0, window_s=None, t_e=T_E, n_steps=800, campaign="g_nn")
    with pytest.raises(ValueError, match=r"needs n_steps"):
        label_runs(cut, h_min=100.0, window_s=None, t_e=T_E)
    with pytest.raises(ValueError, match=r"run 0: 800 rows .* 600 steps"):  # longer than configured: also wrong
        label_runs(df, h_min=100.0, window_s=None, t_e=T_E, n_steps=600)
    # a windowed label checks the configured length too when it is given
    with pytest.raises(ValueError, match=r"campaign 'eta_sweep', run 1"):
        label_runs(cut, h_min=100.0, window_s=20.0, t_e=T_E, n_steps=800, campaign="eta_sweep")
    assert list(label_runs(cut, h_min=100.0, window_s=20.0, t_e=T_E)["gamma"]) == [1, 1, 1]


def test_window_is_half_open_in_steps():
    df = make_sweep([1.0], [False], duration=10.0)
    # a violation exactly at t = window_s lies outside [0, window_s)
    df.loc[np.isclose(df["t"], 5.0), "height_m"] = 50.0
    assert label_runs(df, h_min=100.0, window_s=5.0, t_e=T_E)["gamma"].iloc[0] == 1
    assert label_runs(df, h_min=100.0, window_s=5.05, t_e=T_E)["gamma"].iloc[0] == -1


def test_window_longer_than_run_raises_naming_key():
    df = make_sweep([1.0, 2.0], [False, False], duration=20.0)
    label_runs(df, h_min=100.0, window_s=20.0, t_e=T_E)  # exactly the run: fine
    with pytest.raises(ValueError, match=r"verification\.window_s = 30.0 s is longer than run 0"):
        label_runs(df, h_min=100.0, window_s=30.0, t_e=T_E)
    with pytest.raises(ValueError, match=r"verification\.window_s"):
        label_runs(df, h_min=100.0, window_s=-1.0, t_e=T_E)


def test_label_input_checks():
    df = make_sweep([1.0, 2.0], [False, False], duration=5.0)
    with pytest.raises(ValueError, match="missing or duplicate"):
        label_runs(df.drop(index=10), h_min=100.0, window_s=5.0, t_e=T_E)
    bad = df.copy()
    bad.loc[3, "eta"] = 7.0
    with pytest.raises(ValueError, match="'eta' is not one finite value"):
        label_runs(bad, h_min=100.0, window_s=5.0, t_e=T_E)
    with pytest.raises(ValueError, match="lacks column"):
        label_runs(df.drop(columns="height_m"), h_min=100.0, window_s=5.0)
    # t_e inferred from the data
    assert (label_runs(df, h_min=100.0, window_s=5.0)["n_rows"] == 100).all()


# ------------------------------------------------------------------------------------------ backoff
@pytest.mark.parametrize("eta_sat, expected", [(4.7, 5.0), (3.69, 4.0), (5.0, 5.5), (0.0, 0.5), (4.5, 5.0),
                                               (4.4999999, 4.5), (9.99, 10.0)])
def test_round_up_strictly_above(eta_sat, expected):
    assert round_up_to_grid(eta_sat, 0.5) == expected


def test_round_up_float_multiples():
    assert round_up_to_grid(0.3, 0.1) == pytest.approx(0.4)  # 0.3 / 0.1 = 2.9999999999999996


def test_threshold_recovered_exactly():
    etas = threshold_etas()
    df = make_sweep(etas, etas < 3.7, duration=31.0)
    lab = label_runs(df, h_min=100.0, window_s=30.0, t_e=T_E)
    b = compute_backoff(lab, 0.5)
    assert b.eta_sat == 3.69 == etas[etas < 3.7].max()
    assert b.eta == 4.0
    assert b.n_runs == 100 and b.n_violated == int((etas < 3.7).sum())
    assert not b.no_violation


def test_no_satisfied_run_raises_clear_error():
    df = make_sweep([1.0, 5.0, 9.0], [True, True, True], duration=5.0, dip_at=2.0)
    lab = label_runs(df, h_min=100.0, window_s=5.0, t_e=T_E)
    with pytest.raises(ValueError, match="no run of the η-sweep satisfied.*sweep range is too small"):
        compute_backoff(lab, 0.5)
    with pytest.raises(ValueError, match="no run of the η-sweep satisfied"):
        build_psat_report(lab, settings(window_s=5.0), h_min=100.0)


def test_no_violated_run_gives_zero_and_half_with_message():
    etas = np.linspace(0.0, 10.0, 21)
    lab = label_runs(make_sweep(etas, np.zeros(21, bool), duration=5.0), h_min=100.0, window_s=5.0, t_e=T_E)
    rep = build_psat_report(lab, settings(window_s=5.0), h_min=100.0)
    assert rep["eta_sat"] == 0.0 and rep["eta"] == 0.5 and rep["no_violation"] is True
    assert any("no run violated" in m for m in rep["messages"])
    for kind in ("svm", "gp"):  # one class: no curve, a reason, no crash
        assert rep[kind]["p_sat"] is None and "only one class" in rep[kind]["reason"]
    json.dumps(rep, allow_nan=False)


def test_extrapolation_is_flagged():
    lab = pd.DataFrame({"run": [0, 1, 2], "eta": [1.0, 2.0, 9.0], "gamma": [1, 1, -1],
                        "robustness": [1.0, 1.0, -1.0]})
    b = compute_backoff(lab, 0.5)
    assert b.eta_sat == 9.0 and b.eta == 9.5
    assert any("extrapolation" in m for m in b.messages)


# -------------------------------------------------------------------------------------------- p_sat
def _check_rising(rec, grid):
    p = np.asarray(rec["p_sat"])
    assert rec["eta"] == pytest.approx(list(grid))
    assert np.all((p >= 0) & (p <= 1))
    assert p[0] < p[-1]
    assert p[grid < 2.0].mean() < 0.3 < 0.7 < p[grid > 6.0].mean()


def test_psat_curves_rise_on_threshold_data():
    etas = threshold_etas()
    gamma = np.where(etas < 3.7, -1, 1)
    grid = eta_curve_grid(0.0, 10.0, 0.05)
    assert grid.size == 201 and grid[-1] == 10.0
    curves = fit_psat_curves(etas, gamma, grid, random_state=0)
    for kind in ("svm", "gp"):
        _check_rising(curves[kind], grid)
    again = fit_psat_curves(etas, gamma, grid, random_state=0)
    assert again["svm"]["p_sat"] == curves["svm"]["p_sat"]  # seeded: deterministic
    assert again["gp"]["p_sat"] == curves["gp"]["p_sat"]


def test_psat_curves_rise_on_noisy_labels():
    rng = np.random.default_rng(11)
    etas = rng.uniform(0.0, 10.0, 150)
    p_true = 1.0 / (1.0 + np.exp(-(etas - 4.0) / 0.7))
    gamma = np.where(rng.uniform(size=etas.size) < p_true, 1, -1)
    grid = eta_curve_grid(0.0, 10.0, 0.05)
    curves = fit_psat_curves(etas, gamma, grid, random_state=0)
    for kind in ("svm", "gp"):
        _check_rising(curves[kind], grid)
        assert isinstance(curves[kind]["monotone"], bool) and curves[kind]["max_decrease"] >= 0


# -------------------------------------------------------------------------------------- artifacts
def test_fit_psat_from_files_and_read_backoff(tmp_path):
    etas = threshold_etas(60, seed=5)
    df = make_sweep(etas, etas < 3.7, duration=70.0)
    src = tmp_path / "results/campaigns/eta_sweep.parquet"
    src.parent.mkdir(parents=True)
    write_parquet_atomic(df, src)
    js, png = tmp_path / "v/psat.json", tmp_path / "v/psat.png"
    fit_psat_from_files(src, js, png, settings(), h_min=100.0, t_e=T_E)
    rep = json.loads(js.read_text())
    for key in ("eta_sat", "eta", "n_runs", "n_violated", "window_s", "svm", "gp", "labels"):
        assert key in rep
    assert rep["eta_sat"] == 3.69 and rep["eta"] == 4.0 and rep["eta_source"] == "computed"
    assert rep["n_runs"] == 60 and rep["window_s"] == 70.0 and rep["campaign"] == "eta_sweep"
    assert len(rep["labels"]) == 60 and set(rep["labels"][0]) == {"run", "eta", "gamma", "robustness"}
    assert len(rep["svm"]["eta"]) == len(rep["svm"]["p_sat"]) == 201
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in js.parent.iterdir() if p.name.startswith(".")]  # no temp files left
    assert read_backoff(js) == 4.0

    fit_psat_from_files(src, js, png, settings(eta_override=5.0), h_min=100.0, t_e=T_E)
    rep = json.loads(js.read_text())
    assert (rep["eta"], rep["eta_computed"], rep["eta_override"], rep["eta_source"]) == (5.0, 4.0, 5.0, "override")
    assert read_backoff(js) == 5.0


def test_the_certified_rule_takes_the_largest_dip_of_the_dip_campaigns(tmp_path):
    """Both rules' η in psat.json; the certified one flows downstream: the largest whole-run dip of the dip
    campaigns (the sweep and an η = 0 campaign) plus the margin, rounded up, whatever the sweep's paper η."""
    etas = threshold_etas(60, seed=5)
    sweep = make_sweep(etas, etas < 3.7, duration=70.0)
    src = tmp_path / "eta_sweep.parquet"
    write_parquet_atomic(sweep, src)
    zero = make_sweep(np.zeros(8), np.ones(8, dtype=bool), duration=70.0).assign(campaign="train_eta0")
    zero_path = tmp_path / "train_eta0.parquet"
    write_parquet_atomic(zero, zero_path)
    steps = int(round(70.0 / T_E))
    js, png = tmp_path / "psat.json", tmp_path / "psat.png"
    cfg = settings(rule="certified", certified={"dip_campaigns": ["train_eta0", "eta_sweep"], "margin_m": 2.0,
                                                "tail_quantile": 0.8})
    fit_psat_from_files(src, js, png, cfg, h_min=100.0, t_e=T_E, n_steps=steps,
                        dip_tables={"train_eta0": (zero_path, steps), "eta_sweep": (src, steps)})
    rep = json.loads(js.read_text())
    labels = pd.concat([label_runs(t, h_min=100.0, window_s=None, t_e=T_E, n_steps=steps) for t in (zero, sweep)])
    largest = float((labels["eta"] - labels["robustness"]).max())
    assert rep["certified"]["largest_dip_m"] == pytest.approx(largest)
    assert rep["certified"]["n_dips"] == 68 and len(rep["certified"]["dips"]) == 68
    expected = (np.floor((largest + 2.0) / 0.5 + 1e-9) + 1) * 0.5
    assert rep["eta_certified"] == pytest.approx(expected) and rep["eta"] == rep["eta_computed"] == rep["eta_certified"]
    assert rep["eta_paper"] == 4.0 and rep["rule"] == "certified"
    assert read_backoff(js) == pytest.approx(expected)
    assert "tail_check" in rep["certified"] and rep["certified"]["tail_verdict"]
    with pytest.raises(ValueError, match="needs the dip campaigns"):
        fit_psat_from_files(src, js, png, cfg, h_min=100.0, t_e=T_E, n_steps=steps)


def test_psat_png_is_deterministic_without_metadata(tmp_path):
    """psat.png is written by figures.save_png: the same report gives the same bytes, with no Software chunk
    (it is also the report's η-sweep figure, copied by rule figures)."""
    etas = threshold_etas(40, seed=2)
    labels = label_runs(make_sweep(etas, etas < 3.7, duration=6.0, dip_at=2.0), h_min=100.0, window_s=5.0, t_e=T_E)
    rep = build_psat_report(labels, settings(window_s=5.0), h_min=100.0)
    a, b = tmp_path / "a" / "psat.png", tmp_path / "b" / "psat.png"
    plot_psat(rep, a)
    plot_psat(rep, b)
    data = a.read_bytes()
    assert data[:4] == b"\x89PNG" and data == b.read_bytes()
    assert b"Software" not in data and b"matplotlib" not in data
    assert not [p for p in a.parent.iterdir() if p.name != "psat.png"]  # no temp file left
    import towkite.report.figures as F
    assert not hasattr(F, "fig_eta_sweep")  # one rendering of the η-sweep


def test_artifact_writers_leave_no_temp_file_on_failure(tmp_path):
    from towkite.artifacts import replace_atomic, write_bytes_atomic, write_text_atomic

    target = tmp_path / "out.bin"
    write_bytes_atomic(b"old", target)

    def broken(tmp):
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        replace_atomic(target, broken)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    write_text_atomic("new\n", target)
    assert target.read_text() == "new\n"


def test_read_backoff_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="fit_psat"):
        read_backoff(tmp_path / "nope.json")
    bad = tmp_path / "psat.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"not valid JSON.*fit_psat"):
        read_backoff(bad)
    bad.write_text(sealed_json_text({"eta": None}))
    with pytest.raises(ValueError, match="no finite 'eta'"):
        read_backoff(bad)


def test_settings_from_the_config_section():
    s = VerificationSettings.from_config(PAPER_VERIFICATION)
    assert s.window_s == PAPER_VERIFICATION["window_s"] and s.eta_override is None
    assert set(s.psat_params()) == {"rule", "window_s", "eta_grid_m", "eta_override", "curve", "random_state",
                                    "certified", "confidence"}
    assert s.rule == "certified" and s.certified["dip_campaigns"] == ("train_eta0", "eta_sweep")
    with pytest.raises(ValueError, match="verification.rule"):
        VerificationSettings.from_config({**PAPER_VERIFICATION, "rule": "mine"})
    with pytest.raises(ValueError, match="joint_certificates names"):
        VerificationSettings.from_config({**PAPER_VERIFICATION, "joint_certificates": ["host", "qemu"]})
    assert VerificationSettings.from_config({**PAPER_VERIFICATION, "eta_override": 5}).eta_override == 5.0
    with pytest.raises(ValueError, match="eta_min"):
        VerificationSettings.from_config({**PAPER_VERIFICATION, "curve": {"eta_min": 5, "eta_max": 1, "step": 0.1}})


# ------------------------------------------------------------------------------------ snakemake rules
def _snakemake(workdir, *args):
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).with_name("snakemake")
    return subprocess.run([str(exe), "-s", "Snakefile", "--cores", "1", "--nolock", *args], cwd=workdir,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_rules_end_to_end(tmp_path):
    """verify.smk (with common.smk) on a valid config: dry run from clean, real run, rerun on a changed sweep."""
    import time

    cfg = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
    for name in [n for n, c in cfg["campaigns"].items() if c["source"] == "native" or c["role"] == "pairing"]:
        del cfg["campaigns"][name]  # their tables come from the firmware's C (tests/test_equality.py), the pairing's
    cfg["verification"]["certificates"] = {n: c for n, c in cfg["verification"]["certificates"].items()
                                           if c["campaign"] in cfg["campaigns"]}  # with their native certificates
    sizes = {"eta_sweep": 40, "cert_host": 30, "cert_hil": 10, "val_nn_eta": 5, "val_nn_eta_d1": 5,
             "val_nn_eta_d2": 5}
    for name, runs in sizes.items():
        cfg["campaigns"][name].update(runs=runs, duration=6.0, shards=1)
    for spec in cfg["campaigns"].values():  # a selection re-flies its source's runs, so it keeps their duration
        if spec.get("select") in sizes:
            spec.update(duration=6.0)
    for name, spec in cfg["campaigns"].items():  # the Table II campaigns stay paired
        if spec["role"] == "test":
            spec.update(runs=12, duration=6.0, shards=1)
    cfg["verification"].update(window_s=5.0, guarantee_campaigns=["nn_eta_tc150", "test_rnmpc_eta"],
                               runs_needed=[{"epsilon": 0.01, "delta": 0.05}], rule="paper")
    cfg["verification"]["certified"]["dip_campaigns"] = ["eta_sweep"]
    cfg["verification"]["ledger"] = "ledger.csv"
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    rules = REPO / "workflow" / "rules"
    (tmp_path / "src").symlink_to(REPO / "src")  # common.smk reads the C generator's imports from src/
    (tmp_path / "Snakefile").write_text(
        f'configfile: "config.yaml"\ninclude: "{rules / "common.smk"}"\ninclude: "{rules / "verify.smk"}"\n'
        "rule all:\n    input: ALL_TARGETS\n    default_target: True\n")
    camp = tmp_path / "results" / "campaigns"
    camp.mkdir(parents=True)
    etas = threshold_etas(40, seed=8)
    # the deployed network's weights and the firmware image the HIL campaigns fly (the config's campaign_link),
    # whose hashes the certificate tables must record
    model = cfg["firmware"]["primary_model"]
    weights = tmp_path / "results" / "models" / model / "weights.json"
    image = {"semihost": "firmware_semihost.elf", "uart": "firmware.elf"}[cfg["firmware"]["campaign_link"]]
    elf = tmp_path / "results" / "firmware" / model / image
    for path, data in ((weights, b'{"weights": 1}'), (elf, b"ELF image")):
        path.parent.mkdir(parents=True)
        path.write_bytes(data)
    hashes = {"cert_host": file_sha256(weights), "cert_hil": file_sha256(elf)}
    # the ledger registers the host certificate with these weights, and the HIL one with another image
    host, hil = cfg["campaigns"]["cert_host"], cfg["campaigns"]["cert_hil"]
    reg_host = registration_row(1, "host@test", host["draw_set"], network=file_sha256(weights), runs=30,
                                duration_s=6.0)
    reg_hil = registration_row(2, "hil@test", hil["draw_set"], source="hil", network=file_sha256(weights),
                               image="0" * 64, runs=10, duration_s=6.0)
    (tmp_path / "ledger.csv").write_text(ledger_text([reg_host, reg_hil, result_row(3, reg_host, 0)]))

    def write(frame, name):  # a table with the record rule simulate/merge gives it
        # ψ still, but run 1 of the last validation loops: 3 rad/s winds 9 rad in the smoke window of 3 s
        frame = frame.assign(psi=np.where((name == "val_nn_eta_d2") & (frame["run"] == 1), 3.0 * frame["t"], 0.0))
        depends = campaign_dependencies(cfg["campaigns"][name], campaign_sections(cfg, name))
        record = campaign_record(name, cfg["campaigns"][name], None if name == "eta_sweep" else 4.0, hashes.get(name),
                                 depends)
        write_parquet_atomic(frame, camp / f"{name}.parquet", metadata={RECORD_KEY: record})

    write(make_sweep(etas, etas < 3.7, duration=6.0, dip_at=2.0), "eta_sweep")
    write(make_sweep(np.full(30, 4.0), np.zeros(30, bool), duration=6.0), "cert_host")
    write(make_sweep(np.full(10, 4.0), np.arange(10) == 2, duration=6.0, dip_at=2.0), "cert_hil")
    for name in ("val_nn_eta", "val_nn_eta_d1", "val_nn_eta_d2"):
        write(make_sweep(np.full(5, 4.0), np.zeros(5, bool), duration=6.0), name)
    write(make_sweep(np.full(12, 4.0), np.zeros(12, bool), duration=6.0), "nn_eta_tc150")
    write(make_sweep(np.full(12, 4.0), np.arange(12) == 3, duration=6.0, dip_at=5.8), "test_rnmpc_eta")

    dry = _snakemake(tmp_path, "-n")
    assert dry.returncode == 0, dry.stderr
    assert "fit_psat" in dry.stdout and "guarantee" in dry.stdout

    run = _snakemake(tmp_path)
    assert run.returncode == 0, run.stderr
    out = tmp_path / "results" / "verification"
    assert read_backoff(out / "psat.json") == 4.0
    g = json.loads((out / "guarantee.json").read_text())
    assert g["campaigns"]["nn_eta_tc150"]["satisfied"] == 12
    assert g["campaigns"]["test_rnmpc_eta"]["satisfied"] == 11
    assert g["runs_needed"][0]["runs"] == 299
    certs = {c["name"]: c for c in g["certificates"]}
    assert set(certs) == {"host", "hil"}  # the RNMPC's runs are a plain bound, not a certificate
    assert (certs["host"]["satisfied"], certs["hil"]["satisfied"]) == (30, 9)
    assert not any(c["passed"] for c in certs.values())  # 30 and 10 runs cannot show 0.99
    # each network certificate names the weights it flew, on the host or generated into the firmware
    assert certs["host"]["network_sha256"] == certs["hil"]["network_sha256"] == file_sha256(weights)
    # the host one is the registered statement and reproduces its result; the HIL one flew another image
    assert certs["host"]["registered"] and certs["host"]["ledger_row"] == 1 and certs["host"]["reproduces"]
    assert certs["host"]["delta"] == 0.0025 and certs["hil"]["image_sha256"] == file_sha256(elf)
    assert not certs["hil"]["registered"] and g["joint"]["confidence"] is None
    assert [p["campaign"] for p in g["progress"]] == ["val_nn_eta", "val_nn_eta_d1", "val_nn_eta_d2"]
    # the lost figure-eight, per validation step, certificate and listed campaign (config verification.figure_eight)
    lost = [(p["figure_eight"]["lost"], p["figure_eight"]["looping"], p["figure_eight"]["lost_runs"])
            for p in g["progress"]]
    assert lost == [(0, 0, []), (0, 0, []), (1, 1, [1])]
    assert (certs["host"]["figure_eight"]["runs"], certs["hil"]["figure_eight"]["runs"]) == (30, 10)
    assert g["campaigns"]["nn_eta_tc150"]["figure_eight"]["lost"] == 0
    assert g["joint"]["names"] == ["host", "hil"] and g["rule"]["eta_paper"] == 4.0
    assert (tmp_path / "results/logs/fit_psat.log").exists()
    assert (tmp_path / "results/benchmarks/guarantee.tsv").exists()

    assert "Nothing to be done" in _snakemake(tmp_path, "-n").stdout + _snakemake(tmp_path, "-n").stderr
    # a changed certificate table (new content) reruns the guarantee but not fit_psat
    time.sleep(1.1)
    write(make_sweep(np.full(30, 4.0), np.arange(30) == 0, duration=6.0, dip_at=2.0), "cert_host")
    again = _snakemake(tmp_path, "-n")
    assert again.returncode == 0, again.stderr
    jobs = again.stdout.split("Job stats:")[1].split("Reasons:")[0] if "Job stats:" in again.stdout else again.stdout
    assert "guarantee" in jobs and "fit_psat" not in jobs, again.stdout

    # the rules pass the configured run length (duration / t_e): a truncated run fails, naming campaign and run
    g = make_sweep(np.full(12, 4.0), np.zeros(12, bool), duration=6.0)
    write(g[~((g["run"] == 4) & (g["t"] > 3.0))], "nn_eta_tc150")
    failed = _snakemake(tmp_path, "results/verification/guarantee.json")
    assert failed.returncode != 0
    log = (tmp_path / "results/logs/guarantee.log").read_text()
    assert "campaign 'nn_eta_tc150', run 4" in log and "120 steps" in log, log[-2000:]

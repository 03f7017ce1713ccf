"""The Python API (towkite.api): load_controller, fly, read_certificate, and README.md's example on the smoke run."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import towkite
from towkite.policy.controller import NetworkController
from towkite.policy.network import random_weights
from towkite.sim.closed_loop import COLUMNS

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "config" / "smoke.yaml"


def write_model(root: Path, name: str = "nn_test", with_u_prev: bool = False) -> Path:
    folder = root / "results" / "models" / name
    folder.mkdir(parents=True)
    (folder / "weights.json").write_text(json.dumps(random_weights(with_u_prev=with_u_prev, seed=3), indent=1) + "\n",
                                         encoding="utf-8")
    return folder


# ------------------------------------------------------------------------------------------------ import
def test_importing_towkite_stays_light():
    code = ("import sys, towkite; heavy = ('numpy', 'pandas', 'casadi', 'torch', 'onnx');"
            "print([m for m in heavy if m in sys.modules]); towkite.load_controller;"
            "print([m for m in ('torch', 'onnx') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]", out  # import towkite: nothing heavy
    assert out[1] == "[]", out  # the API: no torch, no onnx
    assert {"load_controller", "fly", "read_certificate", "read_certificates"} <= set(dir(towkite))
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        towkite.nonesuch  # noqa: B018


def test_the_rules_tracked_sources_do_not_follow_the_lazy_api():
    """``towkite/__init__.py`` imports the API by name, so the modules a rule's script imports (its tracked inputs)
    stay those it uses: the C generator's and the ONNX builder's scripts reach no API module and no campaign."""
    from towkite.scripting import imported_sources

    for script in ("firmware_codegen.py", "onnx_export.py"):
        sources = [Path(s).relative_to(REPO / "src").as_posix()
                   for s in imported_sources(REPO / "workflow" / "scripts" / script, REPO / "src")]
        assert "towkite/__init__.py" in sources
        assert not [s for s in sources if s.startswith("towkite/api/") or s == "towkite/campaign.py"], (script, sources)


# ------------------------------------------------------------------------------------------- controller
def test_load_controller_from_the_directory_or_its_weights(tmp_path):
    folder = write_model(tmp_path)
    a, b = towkite.load_controller(folder), towkite.load_controller(folder / "weights.json")
    assert a == b and a.name == "nn_test" and a.features == "x3" and a.columns == ("theta_hat", "phi_hat", "psi_hat")
    assert a.onnx_path is None and a.u_max == 10.0 and len(a.sha256) == 64
    reference = NetworkController(folder / "weights.json")
    x_hat = np.array([[0.6, 0.1, 4.0, 5.0, 10.0], [0.5, -0.2, -7.0, 4.0, 9.0]])  # ψ̂ unwrapped: wrapped inside
    assert a(x_hat[0]) == reference.control(x_hat[0], 0.0).u
    assert np.array_equal(a(x_hat), reference.control_bank(x_hat, np.zeros(2)))
    assert a.control(x_hat[1], 0.0).u == a(x_hat[1, :3])
    with pytest.raises(ValueError, match=r"nn_test: estimates must have shape"):
        a(np.zeros(7))


def test_a_model_directory_without_weights_says_how_to_train_it(tmp_path):
    folder = tmp_path / "results" / "models" / "nn_eta_d2"
    folder.mkdir(parents=True)
    with pytest.raises(FileNotFoundError) as err:
        towkite.load_controller(folder)
    assert str(err.value) == (f"{folder} has no weights.json; train it: snakemake --cores 2 "
                              "results/models/nn_eta_d2/weights.json")
    with pytest.raises(FileNotFoundError, match=r"nn_nonesuch does not exist; give a model directory"):
        towkite.load_controller(tmp_path / "nn_nonesuch")


def test_a_network_on_another_feature_set_is_refused(tmp_path):
    folder = write_model(tmp_path, "nn_u", with_u_prev=True)
    assert towkite.load_controller(folder, features="x3u").features == "x3u"
    with pytest.raises(ValueError) as err:
        towkite.load_controller(folder, features="x3")
    msg = str(err.value)
    assert msg.startswith(f"{folder / 'weights.json'} is a network on the feature set 'x3u'"), msg
    assert "load it with features='x3u'" in msg and "config models.nn_u.features: x3" in msg
    with pytest.raises(ValueError, match="unknown feature set 'x4'"):
        towkite.load_controller(folder, features="x4")
    from towkite.integrity import ChecksumError, sums_text

    (folder / "SHA256SUMS").write_text(sums_text([folder / "weights.json"]), encoding="utf-8")
    assert towkite.load_controller(folder).features == "x3u"  # verified against its sidecar
    (folder / "weights.json").write_text((folder / "weights.json").read_text().replace("10.0", "11.0"))
    with pytest.raises(ChecksumError, match=r"weights.json is damaged: .*retrain it: snakemake --cores 1 --force"):
        towkite.load_controller(folder)
    (folder / "SHA256SUMS").unlink()
    (folder / "weights.json").write_text('{"format": "towkite-mlp-1"', encoding="utf-8")
    with pytest.raises(ValueError, match=r"weights.json: not a weights.json .*snakemake"):
        towkite.load_controller(folder)


# ------------------------------------------------------------------------------------------------- fly
def test_fly_gives_the_rows_of_a_campaign_table(tmp_path):
    network = towkite.load_controller(write_model(tmp_path))
    runs = towkite.fly(network, config=SMOKE, draw_set="test", runs=2, duration=1.0, eta=1.5, campaign="mine")
    assert list(runs.columns) == COLUMNS
    assert len(runs) == 2 * 20 and sorted(runs["run"].unique()) == [0, 1]
    assert (runs["campaign"] == "mine").all() and (runs["controller"] == "nn:nn_test").all()
    assert (runs["eta"] == 1.5).all() and np.allclose(runs["t_c"], 0.15) and (runs["noise_std"] == 0.01).all()
    assert int(runs["ctrl"].sum()) == 2 * 7 and runs[["u", "height_m", "thrust_kN"]].notna().all().all()
    assert runs.attrs["network_sha256"] == network.sha256 and runs.attrs["spec"]["draw_set"] == "test"
    again = towkite.fly(network.weights_path.parent, config=SMOKE, draw_set="test", runs=1, duration=1.0, eta=1.5,
                        campaign="mine")  # a path works too, and run 0 does not depend on the runs beside it
    pd.testing.assert_frame_equal(again.drop(columns="solve_s"),
                                  runs[runs["run"] == 0].drop(columns="solve_s").reset_index(drop=True))


@pytest.mark.parametrize("kwargs, message", [
    ({"t_c": 0.07}, r"fly: t_c = 0\.07 s must be a positive multiple of t_e"),
    ({"duration": 1.01}, r"fly: campaign duration 1\.01 s must be a positive multiple"),
    ({"runs": 0}, r"fly: runs must be an integer >= 1"),
    ({"noise_std": -0.1}, r"fly: noise_std must be a finite number >= 0"),
    ({"eta": float("nan")}, r"fly: eta must be a finite number"),
    ({"draw_set": ""}, r"fly: draw_set must be a non-empty name"),
    ({"config": {"seed": 1}}, r"the config has no kite, sim, ekf, draws; fly needs the sections"),
])
def test_fly_names_the_argument_out_of_range(tmp_path, kwargs, message):
    network = towkite.load_controller(write_model(tmp_path))
    with pytest.raises(ValueError, match=message):
        towkite.fly(network, **{"config": SMOKE, "draw_set": "test", "duration": 1.0, **kwargs})


# ---------------------------------------------------------------------------------------- certificates
CERTIFICATE = {"name": "host", "source": "host", "controller": "nn", "model": "nn_eta_d2", "eta": 3.5, "runs": 6,
               "satisfied": 6, "delta": 0.0025, "confidence": 0.9975, "p_sat_lower": 0.3690, "target": 0.99,
               "passed": False, "network_sha256": "ab" * 32, "registered": True, "ledger_row": 4,
               "family_confidence": 0.995}


def write_guarantee(root: Path, certificates) -> Path:
    path = root / "verification" / "guarantee.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"campaigns": {}, "certificates": certificates}), encoding="utf-8")
    return path


def test_read_certificate_types_its_fields_and_passes_the_others_through(tmp_path):
    future = {**CERTIFICATE, "a_field_of_a_later_version": [1, 2]}
    path = write_guarantee(tmp_path, [future, {**CERTIFICATE, "name": "hil", "network_sha256": None}])
    cert = towkite.read_certificate(path, "host")
    assert (cert.name, cert.runs, cert.satisfied, cert.violated, cert.passed) == ("host", 6, 6, 0, False)
    assert (cert.p_sat_lower, cert.target, cert.confidence) == (0.369, 0.99, 0.9975)
    assert cert.extra["ledger_row"] == 4 and cert["registered"] is True and cert["runs"] == 6
    assert cert["a_field_of_a_later_version"] == [1, 2] and "name" not in cert.extra
    with pytest.raises(TypeError):
        cert.extra["ledger_row"] = 5  # read-only
    assert towkite.read_certificate(path.parent, "hil").network_sha256 is None  # the directory works too
    assert list(towkite.read_certificates(path)) == ["host", "hil"]
    with pytest.raises(KeyError, match="has the certificates host, hil; name the one to read"):
        towkite.read_certificate(path)
    with pytest.raises(KeyError, match="has no certificate 'joint'; it has host, hil"):
        towkite.read_certificate(path, "joint")
    with pytest.raises(KeyError, match="has no field 'nonesuch'"):
        cert["nonesuch"]
    from towkite.integrity import ChecksumError, sealed_json_text

    sealed = {"campaigns": {}, "certificates": [CERTIFICATE]}
    path.write_text(sealed_json_text(sealed, indent=2), encoding="utf-8")  # as rule guarantee writes it
    assert towkite.read_certificate(path).p_sat_lower == 0.369
    path.write_text(path.read_text().replace("0.369", "0.999"), encoding="utf-8")
    with pytest.raises(ChecksumError, match=r"guarantee.json is damaged: .*rebuild it: snakemake"):
        towkite.read_certificate(path)
    minimal = {k: CERTIFICATE[k] for k in ("name", "p_sat_lower", "target", "confidence", "passed", "runs",
                                           "satisfied", "network_sha256")}
    only = write_guarantee(tmp_path / "minimal", [minimal])
    assert towkite.read_certificate(only).extra == {}  # without the ledger's fields, and the only one


@pytest.mark.parametrize("change, message", [
    ({"p_sat_lower": None}, r"p_sat_lower = None is not a number in \[0, 1\]"),
    ({"satisfied": 7}, r"7 satisfied of 6 runs"),
    ({"passed": "yes"}, r"passed a boolean"),
    ({"runs": 6.0}, r"runs = 6\.0 is not a count"),
])
def test_a_bad_certificate_is_named_with_its_file(tmp_path, change, message):
    path = write_guarantee(tmp_path, [{**CERTIFICATE, **change}])
    with pytest.raises(ValueError, match=message) as err:
        towkite.read_certificate(path)
    assert str(err.value).startswith(f"{path}: certificate 0") and "--forcerun guarantee" in str(err.value)


def test_a_missing_certificate_field_or_file_is_named(tmp_path):
    path = write_guarantee(tmp_path, [{k: v for k, v in CERTIFICATE.items() if k != "confidence"}])
    with pytest.raises(ValueError, match=r"certificate 0 \('host'\) has no confidence; .* rebuild it"):
        towkite.read_certificate(path)
    with pytest.raises(FileNotFoundError, match=r"nowhere does not exist; make it: snakemake --cores 2 "
                                                r"results/verification/guarantee.json"):
        towkite.read_certificate(tmp_path / "nowhere")
    path.write_text(json.dumps({"campaigns": {}}), encoding="utf-8")
    with pytest.raises(ValueError, match="has no certificates"):
        towkite.read_certificates(path)


# ------------------------------------------------------------------------------------ on the smoke run
def readme_api_blocks() -> list[str]:
    """The ```python blocks of README.md's section 'Python API' (its subsections included), in order."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = re.search(r"^## Python API\n(.*?)(?=^## )", text, flags=re.M | re.S)
    assert section, "README.md has no section '## Python API'"
    return re.findall(r"^```python\n(.*?)^```", section.group(1), flags=re.M | re.S)


@pytest.mark.slow
def test_the_readme_example_runs_on_the_smoke_results(smoke_run, monkeypatch, capsys):
    """README.md's API example and its ONNX-in-CasADi snippet, exactly as written, in the smoke run's checkout."""
    blocks = readme_api_blocks()
    assert len(blocks) == 2 and "towkite.fly(" in blocks[0] and "ONNXConversion" in blocks[1]
    pytest.importorskip("do_mpc")
    monkeypatch.chdir(smoke_run)
    namespace: dict = {}
    exec(compile(blocks[0], "README.md (Python API, block 1)", "exec"), namespace)
    network, runs, cert = namespace["network"], namespace["runs"], namespace["cert"]
    out = capsys.readouterr().out
    assert network.name == "nn_eta_d2" and list(runs.columns) == COLUMNS and runs["run"].nunique() == 2
    assert cert.name == "host" and cert.network_sha256 == network.sha256 and "the certified network: True" in out
    exec(compile(blocks[1], "README.md (Python API, block 2)", "exec"), namespace)  # rebinds `network` to CasADi's
    u_casadi = float(namespace["network"]([0.6, 0.1, 0.3]))
    assert abs(u_casadi - network([0.6, 0.1, 0.3, 5.0, 10.0])) <= 1e-12


@pytest.mark.slow
def test_fly_gives_the_pipelines_campaign_table(smoke_run, tmp_path):
    """A config's host network campaign, flown through the API with its settings in a process started on the pinned
    processor paths (as the pipeline's jobs are), is its table (solve_s aside)."""
    import os
    import subprocess
    import sys

    from towkite.pinning import pinned_environment

    script = (
        "import sys, yaml, towkite\n"
        "root, name, out = sys.argv[1:]\n"
        "config = yaml.safe_load(open(f'{root}/config/smoke.yaml'))\n"
        "spec = config['campaigns'][name]\n"
        "runs = towkite.fly(f\"{root}/results/models/{spec['model']}\", config=config, draw_set=spec['draw_set'],\n"
        "                   runs=spec['runs'], t_c=spec['t_c'], noise_std=spec['noise_std'],\n"
        "                   duration=spec['duration'], eta=spec['eta'], campaign=name)\n"
        "assert runs.attrs['unpinned'] == [], runs.attrs['unpinned']\n"
        "runs.to_parquet(out)\n")
    env = {**os.environ, **pinned_environment(os.environ)}
    for name in ("nn_eta0_tc150", "nn_eta0_x3u_tc150"):  # x3 and x3u
        out = tmp_path / f"{name}.parquet"
        proc = subprocess.run([sys.executable, "-c", script, str(smoke_run), name, str(out)], env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs = pd.read_parquet(out)
        table = pd.read_parquet(smoke_run / "results" / "campaigns" / f"{name}.parquet")
        pd.testing.assert_frame_equal(runs.drop(columns="solve_s"), table.drop(columns="solve_s"), check_exact=True)


def test_fly_states_whether_its_process_runs_the_pinned_processor_paths(tmp_path, monkeypatch):
    from towkite import pinning

    network = towkite.load_controller(write_model(tmp_path))
    monkeypatch.setattr(pinning, "start_environment", lambda: {"MKL_CBWR": "AUTO"})
    loose = towkite.fly(network, config=SMOKE, draw_set="test", runs=1, duration=0.2)
    assert any("MKL_CBWR='AUTO'" in p for p in loose.attrs["unpinned"])
    monkeypatch.setattr(pinning, "start_environment", lambda: pinning.pinned_environment({}))
    monkeypatch.setattr(pinning, "TORCH_CAPABILITY", __import__("torch").backends.cpu.get_cpu_capability().lower())
    assert towkite.fly(network, config=SMOKE, draw_set="test", runs=1, duration=0.2).attrs["unpinned"] == []

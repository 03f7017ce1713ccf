"""The deployment bundle and the kite animation.

The bundle: a deterministic tarball (the same members give the same bytes), a README written from the data (the
certificate's ledger fields read when present, an unregistered attempt named), refusals that name the fix; the
example built from the extracted tarball alone with the host gcc and arm-none-eabi-gcc; and, on the smoke run, the
pipeline's bundle reproduced byte for byte, its files those the firmware was built from, and its host build's
inputs and estimates on the certificate's recorded measurements equal, bit for bit, to the firmware's under QEMU
(the HIL certificate campaign's table). The animation: deterministic bytes, at most 2 MB and 30 s for a 70 s run.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import shutil
import subprocess
import tarfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from towkite.artifacts import write_json_atomic
from towkite.embedded import bundle as B
from towkite.embedded.bundle_readme import NACK_WHEN, BundleFacts, bundle_readme, certificate_sentence
from towkite.embedded.firmware import prepare_sources
from towkite.embedded.protocol import NACK_CODES
from towkite.embedded.tarball import DIR_MODE, FILE_MODE, read_targz, targz_bytes
from towkite.paper import EKF as PAPER_EKF
from towkite.policy.network import random_weights
from towkite.report.animation import MAX_FRAMES, frame_rows, kite_animation
from towkite.sim.closed_loop import initial_estimate
from towkite.sim.draws import DrawBoxes, draw_run

REPO = Path(__file__).resolve().parents[1]
FIRMWARE_SRC = REPO / "firmware"
X_HAT = ["theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat"]
#: The GIF's limits: size [B] and render time of a 70 s run [s].
GIF_MAX_BYTES, GIF_MAX_RENDER_S = 2_000_000, 30.0

SIZE = {"text": 13768, "data": 0, "bss": 1248, "stack_reserve": 4096, "flash_bytes": 13768, "ram_static_bytes": 1248,
        "total_bytes": 15016, "stack_high_water": 568,
        "q15": {"flash_bytes": 14292, "ram_static_bytes": 1248, "stack_high_water": 560, "total_bytes": 15540}}
TIMING = {"cpi_assumed": 1.25, "clock_hz": 89e6, "icount_shift": 6, "steps": 20, "slack_period_ms": 50.0,
          "nn_instructions": 55354, "nn_ms_at_clock": 0.7774, "ekf_instructions": 71938, "ekf_ms_at_clock": 1.0104,
          "slack_ms_at_50ms": 48.18, "nnq_instructions": 3680, "nnq_ms_at_clock": 0.0517}
DRAWS = {"E0": [4.0, 6.0], "v_m": [8.0, 12.0], "v_A": [0.0, 1.0], "v_f": [0.05, 0.15],
         "v_off": [0.0, 6.283185307179586], "theta0": [0.5, 0.7], "phi0": [-0.3, 0.3], "psi0": [-1.0, 1.0]}
EKF = {"R": [0.01, 0.01], "E0_init": 5.0, "v0_init": 10.0, "P0": PAPER_EKF["P0"]}


def _certificate(**fields) -> dict:
    base = {"name": "hil", "source": "hil", "controller": "nn", "model": "nn_x", "eta": 5.5, "t_c": 0.15,
            "noise_std": 0.01, "duration_s": 70.0, "draw_set": "cert_hil_5", "runs": 1000, "satisfied": 999,
            "delta": 0.0025, "confidence": 0.9975, "p_sat_lower": 0.99402, "target": 0.99, "passed": True,
            "network_sha256": "ab" * 32, "image_sha256": None}
    return {**base, **fields}


def _facts(certificates, weights=None) -> BundleFacts:
    w = weights or random_weights(n_hidden_layers=6, width=10, with_u_prev=False, seed=3)
    return BundleFacts(name="towkite-controller-abababababab", model="nn_x", weights=w, weights_sha256="ab" * 32,
                       t_e=0.05, ekf=EKF, draws=DRAWS, h_min=100.0, size=SIZE, timing=TIMING,
                       certificates=certificates)


# ------------------------------------------------------------------------------------------- the tarball
def test_tarball_is_deterministic_sorted_and_anonymous():
    members = {"b/z.txt": b"z", "b/a/x.c": b"int x;\n", "b/README.md": b"# r\n"}
    first, second = targz_bytes(members), targz_bytes(dict(reversed(members.items())))
    assert first == second
    assert first[4:8] == b"\0\0\0\0" and not first[3] & 0x08  # gzip: mtime 0, no file name
    with tarfile.open(fileobj=gzip.GzipFile(fileobj=io.BytesIO(first)), mode="r:") as tar:
        infos = tar.getmembers()
    assert [i.name for i in infos] == sorted(i.name for i in infos) == ["b", "b/README.md", "b/a", "b/a/x.c", "b/z.txt"]
    for i in infos:
        assert (i.mtime, i.uid, i.gid, i.uname, i.gname) == (0, 0, 0, "", "")
        assert i.mode == (DIR_MODE if i.isdir() else FILE_MODE)


@pytest.mark.parametrize("name", ["/abs.c", "a/../b.c", "./a.c", ""])
def test_tarball_refuses_unsafe_names(name):
    with pytest.raises(ValueError, match="relative POSIX path"):
        targz_bytes({name: b"x"})


# ------------------------------------------------------------------------------------------- the README
def test_readme_states_the_data_and_every_nack():
    text = bundle_readme(_facts([_certificate(registered=True, ledger_row=7, statement="hil@abc", family="family-1",
                                              family_statements=3, family_confidence=0.9925, reproduces=True)]),
                         ["Makefile", "src/ekf.c"])
    for piece in ("t_e = 0.05 s", "every 3 steps (t_c = 0.15 s", "y = [θ, φ] [rad]", "13,768", "1,248", "568",
                  "71,938 instructions ≈ 89,922 cycles, 1.01 ms", "55,354 instructions ≈ 69,192 cycles, 0.777 ms",
                  "≥ 0.994", "99.75 %",
                  "ledger row 7", "`hil@abc`", "≥ 99.25 %", "1000 runs", "70 s each", "η = 5.5 m",
                  "wind phase v_off: [0, 6.283] rad", "do not cover", "- `src/ekf.c`", "[`theta_hat`, `phi_hat`"):
        assert piece in text, piece
    assert set(NACK_WHEN) == set(NACK_CODES)
    for name, code in NACK_CODES.items():
        assert f"| {code} | `{name}` |" in text


def test_readme_names_an_unregistered_attempt_and_reads_missing_ledger_fields():
    unregistered = certificate_sentence(_certificate(registered=False, passed=False), 100.0)
    assert "unregistered attempt" in unregistered and "did not pass" in unregistered
    legacy = certificate_sentence(_certificate(), 100.0)  # a guarantee.json from before the ledger fields
    assert "records no ledger fields" in legacy and "unregistered" not in legacy
    assert "carries no claim" in bundle_readme(_facts([]), [])


# ------------------------------------------------------------------------------------------- the bundle
def _bundle_inputs(root: Path, weights: dict) -> dict:
    gen = prepare_sources(root, weights, PAPER_EKF)
    guarantee = root / "guarantee.json"
    sha = hashlib.sha256((root / "weights.json").read_bytes()).hexdigest()
    image = root / "firmware.elf"
    image.write_bytes(b"image")
    cert = _certificate(network_sha256=sha, image_sha256=hashlib.sha256(b"image").hexdigest(), registered=False)
    write_json_atomic({"certificates": [cert, _certificate(name="other", network_sha256="0" * 64)]}, guarantee)
    write_json_atomic(SIZE, root / "size.json")
    write_json_atomic(TIMING, root / "timing.json")
    return dict(model="nn_x", weights=root / "weights.json",
                sources=[FIRMWARE_SRC / "src" / n for n in B.BUNDLE_SOURCES], generated=sorted(gen.iterdir()),
                makefile=FIRMWARE_SRC / "bundle" / "Makefile", example=FIRMWARE_SRC / "bundle" / "main.c",
                guarantee=guarantee, size_json=root / "size.json", timing_json=root / "timing.json",
                images={"hil": image}, t_e=0.05, ekf=EKF, draws=DRAWS, h_min=100.0)


@pytest.fixture(scope="module")
def made_bundle(tmp_path_factory):
    root = tmp_path_factory.mktemp("bundle")
    inputs = _bundle_inputs(root, random_weights(n_hidden_layers=6, width=10, with_u_prev=False, seed=3))
    return inputs, B.make_bundle(out_dir=root / "deploy", **inputs)


def test_bundle_is_named_by_the_weights_and_carries_their_certificates(made_bundle, tmp_path):
    inputs, tarball = made_bundle
    sha = hashlib.sha256(Path(inputs["weights"]).read_bytes()).hexdigest()
    assert tarball.name == f"towkite-controller-{sha[:12]}.tar.gz"
    manifest = json.loads((tarball.parent / "bundle.json").read_text())
    assert manifest["certificates"] == ["hil"] and manifest["weights_sha256"] == sha
    assert manifest["tarball_sha256"] == hashlib.sha256(tarball.read_bytes()).hexdigest()
    again = B.make_bundle(out_dir=tmp_path, **inputs)
    assert again.read_bytes() == tarball.read_bytes()  # the same inputs, the same bytes
    files = read_targz(tarball)
    top = tarball.name.removesuffix(".tar.gz")
    for src in inputs["sources"]:
        assert files[f"{top}/src/{Path(src).name}"] == Path(src).read_bytes()
    for gen in inputs["generated"]:
        assert files[f"{top}/gen/{gen.name}"] == gen.read_bytes()
    sums = dict(reversed(line.split("  ")) for line in files[f"{top}/SHA256SUMS"].decode().splitlines())
    assert set(sums) == {name.removeprefix(f"{top}/") for name in files} - {"SHA256SUMS"}
    assert all(hashlib.sha256(files[f"{top}/{rel}"]).hexdigest() == digest for rel, digest in sums.items())
    assert "unregistered attempt" in files[f"{top}/README.md"].decode()


def test_bundle_refuses_a_rebuilt_image_and_foreign_sources(tmp_path):
    inputs = _bundle_inputs(tmp_path, random_weights(n_hidden_layers=6, width=10, with_u_prev=False, seed=4))
    Path(inputs["images"]["hil"]).write_bytes(b"rebuilt")
    with pytest.raises(ValueError, match="rebuilt after the certificate; rerun rule `guarantee`"):
        B.make_bundle(out_dir=tmp_path / "d", **inputs)
    with pytest.raises(ValueError, match="BUNDLE_SOURCES"):
        B.make_bundle(out_dir=tmp_path / "d", **{**inputs, "sources": inputs["sources"][1:]})


def _extract(tarball: Path, dest: Path) -> Path:
    with tarfile.open(tarball) as tar:
        tar.extractall(dest, filter="data")
    (top,) = dest.iterdir()
    return top


def _make(top: Path, *targets: str) -> None:
    """make in an extracted bundle, with no include path of the environment (the bundle alone)."""
    env = {k: v for k, v in os.environ.items() if k not in ("CPATH", "C_INCLUDE_PATH", "LIBRARY_PATH")}
    proc = subprocess.run(["make", "-C", str(top), *targets], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "warning" not in proc.stderr.replace("is not implemented and will always fail", ""), proc.stderr


def _example(top: Path, x0, y, ctrl, nn: str = "float") -> tuple[np.ndarray, np.ndarray]:
    """The host example's u (n,) and x_hat (n, 5) on a measurement sequence (floats passed as exact hex), from its
    ``nn`` build (``make host NN=<nn>``)."""
    hexf = lambda v: float(np.float32(v)).hex()  # noqa: E731
    text = " ".join(hexf(v) for v in x0) + "\n" + "".join(
        f"{int(c)} {hexf(a)} {hexf(b)}\n" for c, (a, b) in zip(ctrl, y))
    out = subprocess.run([str(top / "build" / f"host-{nn}" / "example")], input=text, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert all(line.split()[1] == "ok" for line in out) and len(out) == len(y), out[:5]
    vals = np.array([[float.fromhex(v) for v in line.split()[2:]] for line in out])
    return vals[:, 0], vals[:, 2:]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("arm-none-eabi-gcc") is None,
                    reason="needs gcc and arm-none-eabi-gcc")
def test_example_builds_from_the_tarball_alone_and_refuses_bad_measurements(made_bundle, tmp_path):
    _, tarball = made_bundle
    top = _extract(tarball, tmp_path)
    _make(top, "host", "arm")
    _make(top, "arm", "NN=q15")
    assert (top / "build" / "arm-float" / "libtowkite_controller.a").is_file()
    assert (top / "build" / "arm-q15" / "example.elf").is_file()
    text = "0.6 0 0 5 10\n1 0.6 0\n1 nan 0\n1 0.6 1001\n1 0.6 0.01\n"
    out = subprocess.run([str(top / "build" / "host-float" / "example")], input=text, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert [line.split()[:3] for line in out[1:3]] == [["1", "nack", "5"], ["1", "nack", "6"]]
    assert out[0].split()[:2] == ["0", "ok"] and out[3].split()[:2] == ["1", "ok"]


# ------------------------------------------------------------------------------------------- on the smoke run
def _smoke_bundle(smoke_run: Path) -> tuple[Path, dict]:
    deploy = smoke_run / "results" / "deploy"
    manifest = json.loads((deploy / "bundle.json").read_text())
    return deploy / manifest["file"], manifest


@pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("arm-none-eabi-gcc") is None,
                    reason="needs gcc and arm-none-eabi-gcc")
def test_smoke_bundle_computes_what_the_certified_firmware_computed(smoke_run, tmp_path):
    """The host build of the pipeline's bundle, fed the recorded measurements of every HIL campaign of the deployed
    network (the certificate's among them; the Q15 build for the ``nnq`` ones), gives the firmware's inputs and
    estimates under QEMU (the campaign tables) bit for bit."""
    cfg = yaml.safe_load((smoke_run / "config" / "smoke.yaml").read_text())
    model = cfg["firmware"]["primary_model"]
    tarball, manifest = _smoke_bundle(smoke_run)
    weights = smoke_run / "results" / "models" / model / "weights.json"
    assert tarball.name == f"towkite-controller-{hashlib.sha256(weights.read_bytes()).hexdigest()[:12]}.tar.gz"
    top = _extract(tarball, tmp_path)
    for rel in B.BUNDLE_SOURCES:
        assert (top / "src" / rel).read_bytes() == (smoke_run / "firmware" / "src" / rel).read_bytes()
    gen = smoke_run / "results" / "firmware" / model / "gen"
    assert sorted(p.name for p in (top / "gen").iterdir()) == sorted(p.name for p in gen.iterdir())
    for p in gen.iterdir():
        assert (top / "gen" / p.name).read_bytes() == p.read_bytes()
    assert (top / "certificate" / "guarantee.json").read_bytes() == (
        smoke_run / "results" / "verification" / "guarantee.json").read_bytes()
    _make(top, "host", "arm")
    _make(top, "host", "NN=q15")
    certified = {e["campaign"] for e in cfg["verification"]["certificates"].values()}
    campaigns = {c: spec for c, spec in cfg["campaigns"].items() if spec["source"] == "hil" and spec["model"] == model}
    assert certified & set(campaigns), "the smoke config must fly a certificate on the deployed firmware"
    boxes = DrawBoxes.from_config(cfg["draws"])
    for campaign, spec in campaigns.items():
        table = pd.read_parquet(smoke_run / "results" / "campaigns" / f"{campaign}.parquet")
        nn = "q15" if spec["controller"] == "nnq" else "float"
        steps = 0
        for run in sorted(table["run"].unique()):
            rows = table[table["run"] == run].sort_values("t")
            draw = draw_run(cfg["seed"], spec["draw_set"], int(run), boxes)
            assert int(rows["seed"].iloc[0]) == draw.seed
            x0 = initial_estimate(draw, cfg["ekf"]["P0"], cfg["ekf"]["E0_init"], cfg["ekf"]["v0_init"])
            u, x_hat = _example(top, x0, rows[["y_theta", "y_phi"]].to_numpy(), rows["ctrl"].to_numpy(), nn)
            # bit for bit: both are float32 values, the table's as float64
            np.testing.assert_array_equal(u, rows["u"].to_numpy(), err_msg=f"{campaign} run {run}")
            np.testing.assert_array_equal(x_hat, rows[X_HAT].to_numpy(), err_msg=f"{campaign} run {run}")
            steps += len(rows)
        assert steps == spec["runs"] * round(spec["duration"] / cfg["sim"]["t_e"]), campaign


def test_smoke_bundle_reproduces_byte_for_byte(smoke_run, tmp_path):
    """make_bundle on the smoke run's inputs, elsewhere, gives the pipeline's tarball byte for byte."""
    cfg = yaml.safe_load((smoke_run / "config" / "smoke.yaml").read_text())
    model = cfg["firmware"]["primary_model"]
    res = smoke_run / "results"
    tarball, manifest = _smoke_bundle(smoke_run)
    images = {}
    for name, entry in cfg["verification"]["certificates"].items():
        spec = cfg["campaigns"][entry["campaign"]]
        if spec["source"] == "hil" and spec["model"] == model:
            suffix = "_semihost" if cfg["firmware"]["campaign_link"] == "semihost" else ""
            images[name] = res / "firmware" / model / f"firmware{suffix}.elf"
    again = B.make_bundle(
        out_dir=tmp_path, model=model, weights=res / "models" / model / "weights.json",
        sources=[smoke_run / "firmware" / "src" / n for n in B.BUNDLE_SOURCES],
        generated=sorted((res / "firmware" / model / "gen").iterdir()),
        makefile=smoke_run / "firmware" / "bundle" / "Makefile", example=smoke_run / "firmware" / "bundle" / "main.c",
        guarantee=res / "verification" / "guarantee.json", size_json=res / "firmware" / model / "size.json",
        timing_json=res / "firmware" / model / "timing.json", images=images, t_e=cfg["sim"]["t_e"], ekf=cfg["ekf"],
        draws=cfg["draws"], h_min=cfg["kite"]["h_min"])
    assert again.name == tarball.name and again.read_bytes() == tarball.read_bytes()
    assert manifest["certificates"] == [c["name"] for c in json.loads(
        (res / "verification" / "guarantee.json").read_text())["certificates"] if c["model"] == model]


def test_smoke_kite_gif(smoke_run):
    gif = smoke_run / "results" / "figures" / "kite.gif"
    assert gif.read_bytes()[:6] == b"GIF89a" and gif.stat().st_size <= GIF_MAX_BYTES


# ------------------------------------------------------------------------------------------- the animation
def _run(n: int, shift: float) -> pd.DataFrame:
    t = np.arange(n) * 0.05
    return pd.DataFrame({"run": 0, "t": t, "theta": 0.6 + 0.1 * np.sin(0.5 * t + shift),
                         "phi": 0.3 * np.sin(0.25 * t + shift), "height_m": 230.0 + 20.0 * np.sin(0.5 * t + shift),
                         "eta": 5.0})


def test_frames_are_subsampled_and_end_at_the_last_row():
    assert list(frame_rows(60, 0.05)) == [0, 10, 20, 30, 40, 50, 59]
    rows = frame_rows(100_000, 0.05)
    assert len(rows) <= MAX_FRAMES + 1 and rows[-1] == 99_999
    with pytest.raises(ValueError, match="at least one row"):
        frame_rows(0, 0.05)


@pytest.mark.slow
def test_animation_of_a_70_s_run_is_small_quick_and_deterministic(tmp_path):
    rn, nn = _run(1400, 0.0), _run(1400, 0.2)
    t0 = time.perf_counter()
    first = kite_animation(rn, nn, tmp_path / "a.gif", h_min=100.0, title="run 0")
    seconds = time.perf_counter() - t0
    second = kite_animation(rn, nn, tmp_path / "b.gif", h_min=100.0, title="run 0")
    assert first.read_bytes() == second.read_bytes()
    assert first.stat().st_size <= GIF_MAX_BYTES, first.stat().st_size
    assert seconds <= GIF_MAX_RENDER_S, seconds
    from PIL import Image

    with Image.open(first) as im:
        assert im.n_frames == len(frame_rows(1400, 0.05)) and im.info["loop"] == 0
    assert not list(tmp_path.glob(".*"))  # no temporary left beside the output

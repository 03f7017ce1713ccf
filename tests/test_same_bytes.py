"""The same bits on every processor: the smoke config's bit-making stages, as this machine runs them and as a
processor without anything above x86-64-v2 would, give the same artifacts.

The first run is the session's smoke run (``smoke_run`` in conftest.py), as the machine chooses; the second, in a
fresh copy, makes the stages below again and masks, in its environment, every feature above x86-64-v2 that this
machine has, for each library that dispatches on the processor: torch (``ATEN_CPU_CAPABILITY=default``), MKL
(``MKL_ENABLE_INSTRUCTIONS=SSE4_2``), numpy (``NPY_DISABLE_CPU_FEATURES`` of its dispatch targets found here) and
glibc's ifuncs (``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA,...``). Each mask is checked to take effect first
(a mask that cannot be applied fails the test, naming it). The stages: the RNMPC campaign ``train_eta0`` and the
η-sweep, the training of ``nn_eta0`` and ``fit_psat``, the host network campaign ``nn_eta0_tc150`` (lockstep),
the generated C and the firmware images of ``nn_eta0``, and the HIL campaign ``hil_nn_eta0_tc150``. Campaign
tables are compared as data, without the timing columns; everything else byte for byte.

GCC's ``target_clones`` in the NMPC's lanes have no run-time switch (libgcc's CPUID picks the clone); that both
clones give the same bits was measured with a build without them (docs/measurements.md, "2026-12-25 The same
bits on every processor"). OpenBLAS is left as the machine sets it (``OPENBLAS_CORETYPE``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from conftest import copy_workflow, snakemake

pytestmark = pytest.mark.slow

TIMING_COLUMNS = ["solve_s", "label_solve_s"]
MODEL = "nn_eta0"
TABLES = ["train_eta0", "eta_sweep", "nn_eta0_tc150", "hil_nn_eta0_tc150"]
FILES = [f"results/models/{MODEL}/weights.json", f"results/models/{MODEL}/model.pt",
         "results/verification/psat.json",
         *(f"results/firmware/{MODEL}/{image}.elf"
           for image in ("firmware", "firmware_q", "firmware_semihost", "firmware_q_semihost"))]
#: glibc's names (2.36) of the features above x86-64-v2 its ifuncs look at, and the /proc/cpuinfo flag of each.
GLIBC_FEATURES = {"AVX": "avx", "AVX2": "avx2", "FMA": "fma", "FMA4": "fma4", "F16C": "f16c", "BMI1": "bmi1",
                  "BMI2": "bmi2", "LZCNT": "abm", "MOVBE": "movbe", "AVX_VNNI": "avx_vnni", "AVX512F": "avx512f",
                  "AVX512CD": "avx512cd", "AVX512BW": "avx512bw", "AVX512DQ": "avx512dq", "AVX512VL": "avx512vl"}

_PROBE = r"""
import ctypes, json, sys
libm = ctypes.CDLL("libm.so.6")
base = {}
for line in open("/proc/self/maps"):
    fields = line.split()
    if fields[-1].endswith("libm.so.6") and int(fields[2], 16) == 0:
        base = int(fields[0].split("-")[0], 16)
        break
import numpy._core._multiarray_umath as umath
out = {"libm_sin": ctypes.cast(libm.sin, ctypes.c_void_p).value - base,
       "numpy_dispatch": [t for t in umath.__cpu_dispatch__ if umath.__cpu_features__.get(t)]}
import torch
out["torch"] = torch.backends.cpu.get_cpu_capability()
print(json.dumps(out))
"""


def cpu_flags() -> set[str]:
    """The flags of /proc/cpuinfo (this test runs on Linux x86-64 only, as the pipeline does)."""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    raise AssertionError("/proc/cpuinfo has no flags line: the masks of this test cannot be chosen")


def v2_masks() -> dict[str, str]:
    """The environment of a processor without anything above x86-64-v2, for the features this machine has."""
    flags = cpu_flags()
    import numpy._core._multiarray_umath as umath

    numpy_targets = [t for t in umath.__cpu_dispatch__ if umath.__cpu_features__.get(t)]
    glibc = [name for name, flag in GLIBC_FEATURES.items() if flag in flags]
    env = {"ATEN_CPU_CAPABILITY": "default", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2",
           "NPY_DISABLE_CPU_FEATURES": " ".join(numpy_targets) or "X86_V3"}
    if glibc:
        env["GLIBC_TUNABLES"] = "glibc.cpu.hwcaps=" + ",".join(f"-{name}" for name in glibc)
    return env


def probe(env: dict[str, str]) -> dict:
    """libm's sin (its offset: which ifunc variant), numpy's dispatch targets and torch's capability under ``env``."""
    proc = subprocess.run([sys.executable, "-c", _PROBE], env={**os.environ, **env}, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, f"the dispatch probe failed under {env}:\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout)


def test_the_masks_take_effect():
    """Each mask changes what its library runs here, or the machine has nothing it masks."""
    masks, flags = v2_masks(), cpu_flags()
    plain, masked = probe({}), probe(masks)
    assert masked["torch"].lower() == "default", f"ATEN_CPU_CAPABILITY=default did not take: torch runs {masked}"
    assert masked["numpy_dispatch"] == [], (f"NPY_DISABLE_CPU_FEATURES={masks['NPY_DISABLE_CPU_FEATURES']!r} left "
                                            f"numpy's targets {masked['numpy_dispatch']} on")
    if {"fma", "avx2"} <= flags:  # glibc picks its FMA variant of sin here; the mask must move it
        assert masked["libm_sin"] != plain["libm_sin"], (
            f"GLIBC_TUNABLES={masks.get('GLIBC_TUNABLES')!r} did not move libm's sin off its FMA variant: the "
            "installed glibc ignores these tunable names (check them with `ld.so --list-tunables`)")


def _run(root: Path, env: dict[str, str]) -> None:
    targets = [f"results/campaigns/{name}.parquet" for name in TABLES] + FILES
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        snakemake(root, "--cores", "2", *targets, "--configfile", "config/smoke.yaml", timeout=900)
    finally:
        for key, value in old.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture(scope="module")
def two_runs(smoke_run, tmp_path_factory, cache) -> tuple[Path, Path]:
    """The stages as this machine chooses (the session's smoke run), then under :func:`v2_masks` in a fresh copy
    (with an empty compiled-library cache)."""
    masked = copy_workflow(tmp_path_factory.mktemp("masked"))
    _run(masked, v2_masks())
    return smoke_run, masked


@pytest.mark.parametrize("name", TABLES)
def test_campaign_tables_are_the_same_data(two_runs, name):
    chosen, masked = (pd.read_parquet(root / f"results/campaigns/{name}.parquet").drop(columns=TIMING_COLUMNS,
                                                                                      errors="ignore")
                      for root in two_runs)
    differ = [c for c in chosen.columns if not chosen[c].equals(masked[c])]
    assert list(chosen.columns) == list(masked.columns) and not differ, (
        f"{name}: columns {differ} differ between this machine's paths and x86-64-v2's {v2_masks()}")


@pytest.mark.parametrize("rel", FILES)
def test_artifacts_are_the_same_bytes(two_runs, rel):
    chosen, masked = ((root / rel).read_bytes() for root in two_runs)
    assert chosen == masked, f"{rel} differs between this machine's paths and x86-64-v2's {v2_masks()}"


def test_generated_c_is_the_same_bytes(two_runs):
    chosen, masked = (sorted((root / f"results/firmware/{MODEL}/gen").iterdir()) for root in two_runs)
    assert [p.name for p in chosen] == [p.name for p in masked]
    differ = [a.name for a, b in zip(chosen, masked) if a.read_bytes() != b.read_bytes()]
    assert not differ, f"generated C {differ} differs between this machine's paths and x86-64-v2's"

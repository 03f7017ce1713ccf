"""Cross build of the firmware: flags, footprint, the linker's RAM limit, the missing-toolchain message."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from towkite.codegen import random_weights
from towkite.firmware_build import (FIRMWARE_DIR, FirmwareBuildError, build_firmware, firmware_size,
                                    prepare_sources)
from towkite.hil import INSTALL_HINT, ToolMissing, environment_check, require_tool

needs_arm = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                               reason=f"arm-none-eabi-gcc not installed ({INSTALL_HINT})")


@pytest.fixture(scope="module")
def gen_dir(tmp_path_factory):
    return prepare_sources(tmp_path_factory.mktemp("fwgen"), random_weights(seed=3))


@needs_arm
@pytest.mark.parametrize("nn", ["float", "q15"])
def test_build_is_warning_free_and_fits(tmp_path, gen_dir, nn):
    make = [shutil.which("make"), "-C", str(FIRMWARE_DIR), f"GEN_DIR={gen_dir}", f"BUILD_DIR={tmp_path}",
            f"NN={nn}"]
    proc = subprocess.run(make, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "warning:" not in proc.stderr.lower(), proc.stderr
    for flag in ("-mcpu=cortex-m3", "-mthumb", "-mfloat-abi=soft", "-fsingle-precision-constant",
                 "-Wdouble-promotion", "nano.specs", "nosys.specs", "--gc-sections"):
        assert flag in proc.stdout
    elf = tmp_path / ("firmware.elf" if nn == "float" else "firmware_q.elf")
    size = firmware_size(elf)
    assert size["stack_reserve"] == 4096
    assert size["flash_bytes"] <= 512 * 1024 and size["ram_static_bytes"] + size["stack_reserve"] <= 96 * 1024
    assert size["total_bytes"] == size["text"] + 2 * size["data"] + size["bss"]
    assert not any(tmp_path.rglob("*.o")) or not any(FIRMWARE_DIR.rglob("*.o")), "objects leaked into firmware/"


@needs_arm
def test_no_double_precision_code_on_target(tmp_path, gen_dir):
    elf = build_firmware(gen_dir, tmp_path, nn="float")
    nm = subprocess.run([shutil.which("arm-none-eabi-nm"), str(elf)], capture_output=True, text=True).stdout
    for sym in ("__aeabi_dadd", "__aeabi_dmul", "__aeabi_ddiv", "__aeabi_f2d", " sin\n", " cos\n"):
        assert sym not in nm, f"double-precision routine {sym.strip()} linked into the firmware"


@needs_arm
def test_linker_rejects_a_build_over_the_ram_limit(tmp_path, gen_dir):
    with pytest.raises(FirmwareBuildError, match="RAM' overflowed"):
        build_firmware(gen_dir, tmp_path, extra_cflags="-DBIG_STATIC_BUFFER=100000")
    with pytest.raises(FirmwareBuildError, match="RAM' overflowed"):
        build_firmware(gen_dir, tmp_path, stack_reserve=97 * 1024, target="big_stack")


@needs_arm
def test_build_dir_inside_source_tree_is_refused(gen_dir):
    with pytest.raises(FirmwareBuildError, match="outside the source tree"):
        build_firmware(gen_dir, FIRMWARE_DIR / "build")


def test_missing_tool_says_what_to_install(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(ToolMissing) as err:
        require_tool("qemu-system-arm")
    assert "apt-get install --no-install-recommends gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm" \
        in str(err.value)
    with pytest.raises(ToolMissing, match="arm-none-eabi-gcc"):
        environment_check()


# --- HIL agreement bookkeeping (pure Python: no toolchain needed) -------------------------------------

def _campaign(**kw):
    base = {"controller": "nn", "model": "m", "eta": 0.0, "t_c": 0.15, "noise_std": 0.01, "runs": 2,
            "duration": 3.0, "draw_set": "test", "shards": 1}
    return {**base, **kw}


def test_hil_twin_pairs_come_from_the_config():
    from towkite.hil import hil_twin_pairs

    camps = {"nn_a": _campaign(), "nn_a_noise": _campaign(noise_std=0.03), "other": _campaign(),
             "hil_nn_a": _campaign(source="hil"), "hil_nnq_a": _campaign(source="hil", controller="nnq"),
             "hil_b": _campaign(source="hil", t_c=0.1, model="m2"), "nn_b_x": _campaign(t_c=0.1, model="m2"),
             "rnmpc": _campaign(controller="rnmpc", model=None)}
    pairs = hil_twin_pairs(camps)
    assert pairs == [{"hil": "hil_nn_a", "host": "nn_a", "controller": "nn"},
                     {"hil": "hil_nnq_a", "host": "nn_a", "controller": "nnq"},
                     {"hil": "hil_b", "host": "nn_b_x", "controller": "nn"}]
    with pytest.raises(ValueError, match="no host twin"):
        hil_twin_pairs({"hil_x": _campaign(source="hil", t_c=0.05)})
    with pytest.raises(ValueError, match="several"):
        hil_twin_pairs({"hil_x": _campaign(source="hil"), "p": _campaign(), "q": _campaign()})


def test_closed_loop_comparison_on_a_tiny_table():
    import numpy as np
    import pandas as pd

    from towkite.hil import closed_loop_comparison

    host = pd.DataFrame({"run": [0, 0, 1, 1], "thrust_kN": [200.0, 210.0, 190.0, 200.0],
                         "height_m": [120.0, 101.0, 99.0, 130.0]})
    hil = host.assign(thrust_kN=host["thrust_kN"] * 1.002, height_m=[120.0, 99.5, 99.0, 130.0])
    c = closed_loop_comparison(hil, host, h_min=100.0)
    assert c["thrust_host_kN"] == 200.0 and np.isclose(c["thrust_rel_diff"], 0.002)
    assert c["violation_max_host_m"] == 1.0 and c["violation_avg_hil_m"] == pytest.approx(1.5 / 4)
    with pytest.raises(ValueError, match="different runs"):
        closed_loop_comparison(hil[hil["run"] == 0], host, 100.0)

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

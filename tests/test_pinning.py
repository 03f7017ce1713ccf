"""towkite.pinning: the switches every job starts with, merged with the user's, and the checks of a process."""

from __future__ import annotations

import pytest

from towkite import pinning as P


def test_pins_replace_torch_and_mkl_and_extend_the_users_masks():
    env = {"ATEN_CPU_CAPABILITY": "avx512", "MKL_CBWR": "AVX2", "NPY_DISABLE_CPU_FEATURES": "AVX512_SKX,X86_V4",
           "GLIBC_TUNABLES": "glibc.malloc.check=3:glibc.cpu.hwcaps=-SSSE3,-AVX2"}
    got = P.pinned_environment(env)
    assert got["ATEN_CPU_CAPABILITY"] == "default" and got["MKL_CBWR"] == "COMPATIBLE"
    assert got["NPY_DISABLE_CPU_FEATURES"].split() == ["AVX512_SKX", "X86_V4", "X86_V3", "AVX512_ICL", "AVX512_SPR"]
    entries = got["GLIBC_TUNABLES"].split(":")
    assert entries[0] == "glibc.malloc.check=3" and len(entries) == 2
    masks = entries[1].removeprefix("glibc.cpu.hwcaps=").split(",")
    assert masks[:2] == ["-SSSE3", "-AVX2"] and masks.count("-AVX2") == 1
    assert {f"-{name}" for name in P.GLIBC_MASKED} <= set(masks)


def test_a_strict_compatible_mkl_branch_is_kept():
    assert P.pinned_environment({"MKL_CBWR": "COMPATIBLE,STRICT"})["MKL_CBWR"] == "COMPATIBLE,STRICT"


def test_pin_environment_sets_the_variables_and_drops_numpys_enable_list():
    env = {"NPY_ENABLE_CPU_FEATURES": "X86_V3", "PATH": "/bin"}
    P.pin_environment(env)
    assert "NPY_ENABLE_CPU_FEATURES" not in env and env["PATH"] == "/bin"
    assert env["ATEN_CPU_CAPABILITY"] == "default" and "glibc.cpu.hwcaps=-AVX" in env["GLIBC_TUNABLES"]


def test_an_unpinned_process_is_named_with_the_fix(monkeypatch):
    monkeypatch.setattr(P, "start_environment", lambda: {"MKL_CBWR": "AUTO"})
    problems = P.unpinned(torch_loaded=False)
    assert any("MKL_CBWR='AUTO'" in p for p in problems) and any("GLIBC_TUNABLES" in p for p in problems)
    with pytest.raises(RuntimeError, match=r"rule train needs the pinned processor paths.*Snakefile"):
        P.require_pinned("rule train")


def test_a_pinned_start_environment_passes(monkeypatch):
    monkeypatch.setattr(P, "start_environment", lambda: P.pinned_environment({}))
    assert P.unpinned(torch_loaded=False) == []

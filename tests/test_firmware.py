"""Cross build of the firmware: flags, footprint, the linker's RAM limit, the missing-toolchain message,
rebuilds when sources or flags change; pure-Python HIL bookkeeping (targets, reply status, QEMU env)."""

from __future__ import annotations

import ast
import logging
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import copy_workflow, snakemake
from towkite import paper
from towkite.embedded.firmware import (
    FOOTPRINT_TARGET_BYTES,
    FirmwareBuildError,
    build_firmware,
    build_host_library,
    firmware_size,
    prepare_sources,
)
from towkite.embedded.protocol import StepReply
from towkite.embedded.qemu import INSTALL_HINT, ToolMissing, environment_check, require_tool
from towkite.embedded.session import HilFeedback
from towkite.embedded.targets import meets_targets
from towkite.policy.network import random_weights

REPO = Path(__file__).resolve().parents[1]
#: The firmware's sources, given to every build explicitly (the library does not locate them).
FIRMWARE_DIR = REPO / "firmware"

pytestmark = pytest.mark.slow  # the cross compiler, the host compiler and QEMU
needs_arm = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                               reason=f"arm-none-eabi-gcc not installed ({INSTALL_HINT})")


@pytest.fixture(scope="module")
def gen_dir(tmp_path_factory):
    # The larger input set [θ̂, φ̂, ψ̂, u_prev] (x3u); test_hil and test_codegen build both feature sets.
    return prepare_sources(tmp_path_factory.mktemp("fwgen"), random_weights(with_u_prev=True, seed=3), paper.EKF)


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
    elf = build_firmware(FIRMWARE_DIR, gen_dir, tmp_path, nn="float", stack_reserve=4096)
    nm = subprocess.run([shutil.which("arm-none-eabi-nm"), str(elf)], capture_output=True, text=True).stdout
    for sym in ("__aeabi_dadd", "__aeabi_dmul", "__aeabi_ddiv", "__aeabi_f2d", " sin\n", " cos\n"):
        assert sym not in nm, f"double-precision routine {sym.strip()} linked into the firmware"


@needs_arm
def test_linker_rejects_a_build_over_the_ram_limit(tmp_path, gen_dir):
    with pytest.raises(FirmwareBuildError, match="RAM' overflowed"):
        build_firmware(FIRMWARE_DIR, gen_dir, tmp_path, nn="float", stack_reserve=4096,
                       extra_cflags="-DBIG_STATIC_BUFFER=100000")
    with pytest.raises(FirmwareBuildError, match="RAM' overflowed"):
        build_firmware(FIRMWARE_DIR, gen_dir, tmp_path, nn="float", stack_reserve=97 * 1024, target="big_stack")


@needs_arm
def test_build_dir_inside_source_tree_is_refused(gen_dir):
    with pytest.raises(FirmwareBuildError, match="outside the source tree"):
        build_firmware(FIRMWARE_DIR, gen_dir, FIRMWARE_DIR / "build", nn="float", stack_reserve=4096)


def test_firmware_sources_come_as_an_argument(tmp_path, gen_dir):
    """The library never locates firmware/ itself (an installed package has no such directory): a directory
    that is not the firmware's sources is refused, naming the workflow's FIRMWARE_SRC."""
    for build in (lambda d: build_firmware(d, gen_dir, tmp_path / "b", nn="float", stack_reserve=4096),
                  lambda d: build_host_library(d, gen_dir, tmp_path / "lib")):
        with pytest.raises(FileNotFoundError, match="FIRMWARE_SRC"):
            build(tmp_path)
    import towkite.embedded.firmware as fw

    assert "__file__" not in Path(fw.__file__).read_text()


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
    from towkite.embedded.agreement import hil_twin_pairs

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

    from towkite.embedded.agreement import closed_loop_comparison

    host = pd.DataFrame({"run": [0, 0, 1, 1], "thrust_kN": [200.0, 210.0, 190.0, 200.0],
                         "height_m": [120.0, 101.0, 99.0, 130.0]})
    hil = host.assign(thrust_kN=host["thrust_kN"] * 1.002, height_m=[120.0, 99.5, 99.0, 130.0])
    c = closed_loop_comparison(hil, host, h_min=100.0)
    assert c["thrust_host_kN"] == 200.0 and np.isclose(c["thrust_rel_diff"], 0.002)
    assert c["violation_max_host_m"] == 1.0 and c["violation_avg_hil_m"] == pytest.approx(1.5 / 4)
    with pytest.raises(ValueError, match="different runs"):
        closed_loop_comparison(hil[hil["run"] == 0], host, 100.0)


def _tables_with_records(tmp_path, specs, records):
    """A tiny campaign table per campaign of ``specs``, carrying ``records[name]`` (None: no record at all)."""
    import pandas as pd

    from towkite.artifacts import write_parquet_atomic
    from towkite.sim.records import RECORD_KEY

    tables = {}
    for name in specs:
        path = tmp_path / f"{name}.parquet"
        frame = pd.DataFrame({"run": [0], "t": [0.0], "thrust_kN": [200.0], "height_m": [120.0]})
        record = records.get(name)
        write_parquet_atomic(frame, path, metadata={RECORD_KEY: record} if record is not None else None)
        tables[name] = path
    return tables


def test_hil_agreement_refuses_a_table_made_for_another_campaign(tmp_path):
    """Every table the agreement reads is checked against its campaign's config entry before the firmware
    runs: a table without a record, or copied over another campaign's, fails naming the file."""
    from towkite.embedded.agreement import check_tables, hil_agreement
    from towkite.embedded.session import HilSettings
    from towkite.sim.records import campaign_record

    specs = {"nn_a": _campaign(source="host", role="test"), "hil_nn_a": _campaign(source="hil", role="test")}
    pairs = [{"hil": "hil_nn_a", "host": "nn_a", "controller": "nn"}]
    settings = HilSettings(icount_shift=6, timeout_s=5.0, spin_s=0.0, clock_hz=paper.CLOCK_HZ, cpi=1.25)
    good = {n: campaign_record(n, specs[n], 0.0, "0" * 64) for n in specs}

    def agree(records):
        return hil_agreement(pairs=pairs, tables=_tables_with_records(tmp_path, specs, records), specs=specs,
                             replay_campaign="nn_a", replay_runs=[0], elf=tmp_path / "missing.elf",
                             elf_q=tmp_path / "missing_q.elf", settings=settings, seed=1, draws={}, ekf={},
                             h_min=100.0, artifact="agreement.json")

    with pytest.raises(ValueError, match=r"hil_nn_a\.parquet carries no campaign record"):
        agree({"nn_a": good["nn_a"]})
    copied = {"nn_a": good["nn_a"], "hil_nn_a": good["nn_a"]}  # the host table copied over the HIL one
    with pytest.raises(ValueError, match=r"(?s)hil_nn_a\.parquet is not the table campaign 'hil_nn_a'.*"
                                         r"source: recorded 'host'"):
        agree(copied)
    with pytest.raises(ValueError, match=r"config entry of campaigns \['hil_nn_a'\]"):
        hil_agreement(pairs=pairs, tables=_tables_with_records(tmp_path, specs, good), specs={"nn_a": specs["nn_a"]},
                      replay_campaign="nn_a", replay_runs=[0], elf="x.elf", elf_q="y.elf", settings=settings,
                      seed=1, draws={}, ekf={}, h_min=100.0, artifact="agreement.json")
    check_tables(_tables_with_records(tmp_path, specs, good), specs, list(specs))  # tables made for their campaigns


def test_firmware_summary_refuses_an_empty_or_incomplete_artifact(tmp_path):
    """Rule firmware_summary publishes the primary model's size.json and timing.json only if both are complete:
    an empty file, NaN, a missing figure or one that is not a positive finite number fails naming the file and
    the rule that makes it (the report would print "nan MHz"), and nothing is published."""
    import json

    from towkite.embedded.firmware import SIZE_FIGURES
    from towkite.embedded.summary import publish_firmware_summary
    from towkite.embedded.timing import TIMING_FIGURES
    from towkite.integrity import sealed_json_text

    size, timing = tmp_path / "m" / "size.json", tmp_path / "m" / "timing.json"
    size.parent.mkdir()
    out = {"size_out": tmp_path / "size.json", "timing_out": tmp_path / "timing.json"}
    good_size = {**{k: 100 for k in SIZE_FIGURES}, "q15": {k: 100 for k in SIZE_FIGURES},
                 "target_total_bytes": 16000, "meets_targets": {"total_bytes": True}}
    good_timing = {**{k: 1.5 for k in TIMING_FIGURES}, "targets": {}, "meets_targets": {}}
    size.write_text(sealed_json_text(good_size))

    def publish(timing_text):
        timing.write_text(timing_text)
        publish_firmware_summary(size_json=size, timing_json=timing, **out)

    publish(sealed_json_text(good_timing))
    assert out["size_out"].read_bytes() == size.read_bytes()
    assert out["timing_out"].read_bytes() == timing.read_bytes()
    for f in out.values():
        f.unlink()
    bad = [("", r"timing\.json is empty; .*rule 'firmware_timing'"),
           (sealed_json_text({}), r"timing\.json lacks \['clock_hz'"),
           (json.dumps({**good_timing, "clock_hz": float("nan")}), r"timing\.json holds NaN"),
           (sealed_json_text({**good_timing, "clock_hz": None}),
            r"timing\.json: clock_hz = None is not a positive finite"),
           (sealed_json_text({**good_timing, "cpi_assumed": 0.0}), r"cpi_assumed = 0\.0 is not a positive finite"),
           (sealed_json_text({**good_timing, "ekf_ms_at_clock": True}), r"ekf_ms_at_clock = True is not a finite")]
    for text, message in bad:
        with pytest.raises(ValueError, match=message):
            publish(text)
        assert not any(f.exists() for f in out.values()), f"published despite {text!r}"
    size.write_text(sealed_json_text({**good_size, "q15": {**good_size["q15"], "total_bytes": None}}))
    with pytest.raises(ValueError, match=r"size\.json: q15\.total_bytes = None .*rule 'firmware'"):
        publish(sealed_json_text(good_timing))


def test_a_negative_slack_names_the_clock_the_period_and_the_fix():
    """A slack below zero at the configured clock is an error of rule firmware_timing: the image, the key
    firmware.clock_mhz, the slack, the period and a clock that meets it (the busy time scales as 1 / clock)."""
    from towkite.embedded.timing import DeadlineMissed, check_deadline

    timing = {"clock_mhz": 1.0, "cpi_assumed": 1.25, "slack_period_ms": 50.0, "slack_ms_at_50ms": -112.0,
              "slack_ms_at_50ms_q": -100.0}
    with pytest.raises(DeadlineMissed, match=r"timing\.json: the float image misses its real-time deadline at "
                                             r"firmware\.clock_mhz = 1: .* take 162 ms at 1 MHz .*slack "
                                             r"\(slack_ms_at_50ms\) of -112 ms against the 50 ms period\. Set "
                                             r"firmware\.clock_mhz to at least 3\.3 "):
        check_deadline(timing, "timing.json")
    with pytest.raises(DeadlineMissed, match=r"the Q15 image .*slack_ms_at_50ms_q"):
        check_deadline({**timing, "slack_ms_at_50ms": 0.0}, "timing.json")
    check_deadline({**timing, "slack_ms_at_50ms": 0.0, "slack_ms_at_50ms_q": 20.1}, "timing.json")
    check_deadline({**timing, "slack_ms_at_50ms": 3.0, "slack_ms_at_50ms_q": None}, "timing.json")  # no Q15 image


# --- rebuilds: sources, Makefile and flags -------------------------------------------------------------

def _make(gen_dir, build_dir, *extra):
    proc = subprocess.run([shutil.which("make"), "-C", str(FIRMWARE_DIR), f"GEN_DIR={gen_dir}",
                           f"BUILD_DIR={build_dir}", *extra], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def _compiled(stdout):
    return sorted(re.findall(r" -c -o \S*/(\w+)\.o ", stdout))


@needs_arm
def test_a_flags_change_rebuilds_every_object(tmp_path, gen_dir):
    first = _make(gen_dir, tmp_path)
    assert "main" in _compiled(first) and "ekf_model" in _compiled(first)
    assert _compiled(_make(gen_dir, tmp_path)) == []  # up to date
    changed = _make(gen_dir, tmp_path, "EXTRA_CFLAGS=-DTOWKITE_FLAGS_TEST=1")
    assert _compiled(changed) == _compiled(first), changed  # every object, not just a relink of stale ones
    assert "firmware.elf" in changed
    assert _compiled(_make(gen_dir, tmp_path, "EXTRA_CFLAGS=-DTOWKITE_FLAGS_TEST=1")) == []
    relinked = _make(gen_dir, tmp_path, "EXTRA_CFLAGS=-DTOWKITE_FLAGS_TEST=1", "STACK_RESERVE=8192")
    assert "firmware.elf" in relinked and firmware_size(tmp_path / "firmware.elf")["stack_reserve"] == 8192


def test_firmware_rule_lists_every_firmware_source(tmp_path):
    """``snakemake -n``: rule firmware's inputs include every C source and header of firmware/src, so an edit
    rebuilds the ELFs (and what depends on them)."""
    root = copy_workflow(tmp_path / "wf")
    proc = snakemake(root, "results/firmware/nn_eta_d2/firmware.elf", "-n", "--configfile", "config/smoke.yaml",
                     timeout=300)
    block = proc.stdout[proc.stdout.index("rule firmware:"):]
    inputs = block.split("input:", 1)[1].split("\n", 1)[0]
    listed = {p.strip() for p in inputs.split(",")}
    sources = {f"firmware/src/{p.name}" for p in (REPO / "firmware" / "src").glob("*.[ch]")}
    assert {"firmware/src/node.c", "firmware/src/nn_f32.c", "firmware/src/nn.h"} <= sources
    assert sources <= listed, sorted(sources - listed)
    assert {"firmware/Makefile", "firmware/linker.ld"} <= listed


@pytest.mark.parametrize("script, rule, needed", [
    ("hil_agreement", "hil_agreement", {"pairs", "table_campaigns", "specs", "replay_campaign", "replay_runs",
                                        "hil", "draws", "seed", "ekf", "h_min"}),
    ("firmware_timing", "firmware_timing", {"hil", "timing_steps", "kite", "ekf", "sim", "seed", "draws"}),
    ("firmware_make", "firmware", {"firmware_src", "stack_reserve", "check_steps", "hil", "ekf"}),
])
def test_firmware_scripts_take_their_settings_as_rule_params(script, rule, needed):
    """The stage's scripts read no ``sm.config`` (a config change would not rerun them); every ``sm.params.X``
    a script reads is a param of its rule."""
    tree = ast.parse((REPO / "workflow" / "scripts" / f"{script}.py").read_text())
    attrs = [n for n in ast.walk(tree) if isinstance(n, ast.Attribute)]
    assert not [n for n in attrs if n.attr == "config"], f"{script}.py reads sm.config"
    used = {n.attr for n in attrs if isinstance(n.value, ast.Attribute) and n.value.attr == "params"}
    rules = (REPO / "workflow" / "rules" / "firmware.smk").read_text()
    block = rules[rules.index(f"rule {rule}:"):]
    params = block.split("params:", 1)[1].split("log:", 1)[0]
    declared = set(re.findall(r"^\s*(\w+)=", params, flags=re.M))
    assert needed <= used
    assert used <= declared, sorted(used - declared)


# --- targets ---------------------------------------------------------------------------------------------

def test_meets_targets_flags_and_warns_about_a_missed_target(caplog):
    with caplog.at_level(logging.WARNING):
        met = meets_targets({"a_ms": 0.5, "b_ms": 2.0, "c_ms": float("nan")},
                            {"a": 1.0, "b": 1.0, "c": 1.0, "d": 1.0}, "timing.json",
                            keys={"a": "a_ms", "b": "b_ms", "c": "c_ms", "d": "d_ms"})
    assert met == {"a": True, "b": False, "c": False, "d": False}
    text = caplog.text
    assert "TARGET MISSED in timing.json: b_ms = 2.0" in text and "d_ms = not measured" in text
    assert "a_ms" not in text
    assert FOOTPRINT_TARGET_BYTES == 16_000 and paper.FOOTPRINT_BYTES == 51_320  # 1 kB = 1000 B throughout
    assert meets_targets({"total_bytes": 15_999}, {"total_bytes": FOOTPRINT_TARGET_BYTES}, "size.json") == \
        {"total_bytes": True}


def test_meets_targets_takes_lower_bounds_for_the_names_it_is_told(caplog):
    """A speed-up is met from above; the other names of the same call stay upper bounds."""
    with caplog.at_level(logging.WARNING):
        met = meets_targets({"speedup": 6.9, "faster": 7.0, "median_s": 0.002},
                            {"speedup": 7.0, "faster": 7.0, "median_s": 0.003}, "nmpc.json",
                            at_least=frozenset({"speedup", "faster"}))
    assert met == {"speedup": False, "faster": True, "median_s": True}
    assert "TARGET MISSED in nmpc.json: speedup = 6.9, target >= 7.0" in caplog.text
    assert "faster" not in caplog.text and "median_s" not in caplog.text


# --- HilFeedback without a target: reply status and the network's time on the configured chip -----------

class _StubTarget:
    def __init__(self, status):
        self.status = status

    def step(self, k, y, control_now):
        return StepReply(k, self.status, 1.5, 0.5, np.zeros(5), 1000, 3200 if control_now else 0, 50, 0, 0, 0, 0)


def test_hil_feedback_records_the_firmware_status_and_the_configured_clock():
    fb = HilFeedback(_StubTarget(0), ticks_per_instruction=1.6, clock_hz=50e6, cpi=2.0)
    out = fb.step(np.array([0.6, 0.1]), 0, True)
    assert out.status == "ok" and out.solve_s == pytest.approx(3200 / 1.6 * 2.0 / 50e6)
    assert fb.step(np.array([0.6, 0.1]), 1, False).status == ""
    repeat = HilFeedback(_StubTarget(1), ticks_per_instruction=1.6, clock_hz=paper.CLOCK_HZ, cpi=1.25)
    assert repeat.step(np.array([0.6, 0.1]), 0, True).status == "repeat"
    assert repeat.step(np.array([0.6, 0.1]), 1, False).status == "repeat"
    other = HilFeedback(_StubTarget(7), 1.6, paper.CLOCK_HZ, 1.25)
    assert other.step(np.array([0.6, 0.1]), 0, True).status == "status 7"


def test_importing_hil_leaves_the_environment_alone():
    code = ("import os, towkite.embedded.agreement, towkite.embedded.timing, towkite.embedded.firmware, "
            "towkite.embedded.qemu as h; "
            "print('QEMU_AUDIO_DRV' in os.environ, h.QemuTarget.environment()['QEMU_AUDIO_DRV'])")
    env = {k: v for k, v in os.environ.items() if k != "QEMU_AUDIO_DRV"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.split() == ["False", "none"]


# --- builds that do not depend on where the checkout lies ------------------------------------------------------

def _build_in_copy(root: Path, weights: dict, link: str) -> Path:
    """Generate the sources into ``root/results/firmware/m/gen`` of a workflow copy at ``root`` and build there."""
    gen = prepare_sources(root / "results" / "firmware" / "m", weights, paper.EKF)
    return build_firmware(root / "firmware", gen, root / "results" / "firmware" / "m", nn="float",
                          stack_reserve=4096, link=link)


@needs_arm
def test_image_hashes_do_not_depend_on_the_checkout_path(tmp_path):
    """Two copies of the workflow at different paths (of different lengths) build byte-identical ELFs, UART and
    semihosting link: the whole file's SHA-256 (what ``sha256sum firmware.elf`` prints) is the image's identity."""
    from towkite.embedded.firmware import image_sha256

    weights = random_weights(with_u_prev=True, seed=3)
    roots = [copy_workflow(tmp_path / "a"), copy_workflow(tmp_path / "somewhere_else" / "deeper" / "b")]
    for link in ("uart", "semihost"):
        first, second = (_build_in_copy(root, weights, link) for root in roots)
        assert first.read_bytes() == second.read_bytes(), f"{link} images differ between {roots}"
        digest = image_sha256(first)
        assert re.fullmatch(r"[0-9a-f]{64}", digest) and digest == image_sha256(second)
        out = subprocess.run(["sha256sum", str(first)], capture_output=True, text=True, check=True).stdout
        assert out.split()[0] == digest
        for root in roots:
            assert str(root).encode() not in first.read_bytes()
    with pytest.raises(FileNotFoundError, match=r"missing\.elf does not exist \(build it with the 'firmware' rule\)"):
        image_sha256(tmp_path / "missing.elf")


#: A directory name that a shell or make would run as code if it were not passed as data.
HOSTILE_DIR = "x y_$(touch PWNED)_$(shell touch PWNED)_`touch PWNED`"


@needs_arm
def test_a_checkout_path_with_spaces_dollars_and_parentheses_is_data(tmp_path, gen_dir):
    """A checkout under a directory whose name holds a space, ``$``, parentheses and backquotes builds, and nothing
    in the name runs: no file PWNED appears; ``make`` called directly with such a path refuses it, naming it."""
    from towkite.embedded.firmware import image_sha256

    root = copy_workflow(tmp_path / HOSTILE_DIR / "checkout")
    gen = prepare_sources(root / "results" / "firmware" / "m", random_weights(with_u_prev=True, seed=3), paper.EKF)
    elf = build_firmware(root / "firmware", gen, root / "results" / "firmware" / "m", nn="float",
                         stack_reserve=4096)
    assert elf.is_file() and elf.parent == (root / "results" / "firmware" / "m").resolve()
    clean = build_firmware(FIRMWARE_DIR, gen_dir.parent / "gen", tmp_path / "clean", nn="float", stack_reserve=4096)
    assert firmware_size(elf) == firmware_size(clean)
    direct = subprocess.run([shutil.which("make"), "-C", str(root / "firmware"), f"GEN_DIR={gen}",
                             f"BUILD_DIR={tmp_path / HOSTILE_DIR / 'direct'}"], capture_output=True, text=True)
    assert direct.returncode != 0 and "cannot carry" in direct.stderr, direct.stderr
    assert image_sha256(elf)
    pwned = [p for p in (tmp_path, REPO, Path.cwd(), FIRMWARE_DIR) for p in p.rglob("PWNED")]
    assert not pwned, pwned

"""The firmware's computation on the host (towkite.embedded.native): a HIL campaign's runs flown with the host build
of the firmware's C, in the Python closed loop and in the C loop, give the rows the image gave under QEMU, bit for
bit, float and Q15; the C loop's table of a shard is its tables of the runs concatenated, its thrust and height the
plant's; a measurement the firmware refuses is refused, and the loop names the run and step; the first differing row
of two tables is named."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from towkite import compiled
from towkite.campaign import kite_model, simulate_shard_natively, simulate_shard_with
from towkite.config_yaml import load_config_file
from towkite.embedded.firmware import HostFirmware
from towkite.embedded.native import (
    NativeFeedback,
    NativeLoop,
    build_native_library,
    cached_native_library,
    first_difference,
    native_library_key,
)
from towkite.sim.closed_loop import LoopTiming, initial_estimate
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.plant import true_thrust_and_height
from towkite.verify.backoff import read_backoff

#: The smoke config's HIL campaigns: both networks, float and Q15, at η = 0 and at the backoff, and a certificate.
HIL_CAMPAIGNS = ("hil_nn_eta0_tc150", "hil_nnq_eta0_tc150", "hil_nn_eta_tc150", "hil_nnq_eta_tc150", "cert_hil")


def _table(**columns) -> pd.DataFrame:
    base = {"run": [0, 0, 0, 1, 1, 1], "t": [0.0, 0.05, 0.1, 0.0, 0.05, 0.1], "u": [0.0, 0.1, 0.2, 0.0, -0.1, -0.2],
            "status": ["ok", "", "", "ok", "", ""], "solve_s": [1e-3, 0.0, 0.0, 2e-3, 0.0, 0.0]}
    base.update(columns)
    return pd.DataFrame(base)


def test_equal_tables_have_no_first_difference_but_for_the_columns_left_out():
    assert first_difference(_table(), _table(solve_s=[9.0] * 6)) is None
    assert "solve_s" in first_difference(_table(), _table(solve_s=[9.0] * 6), ignore=())


def test_the_first_difference_names_the_run_the_step_and_every_column_that_differs_there():
    other = _table(u=[0.0, 0.1, 0.2, 0.0, -0.1, np.nextafter(-0.2, 0.0)],
                   status=["ok", "", "", "ok", "", "repeat"])
    message = first_difference(_table(), other)
    assert message.startswith("run 1, step 2, t = 0.1 s (row 5): ") and "u " in message and "status" in message
    assert "run 0" in first_difference(_table(), _table(u=[-0.0, 0.1, 0.2, 0.0, -0.1, -0.2]))  # -0.0 is not 0.0
    assert "columns differ" in first_difference(_table(), _table().drop(columns="status"))
    assert "6 rows against 5" in first_difference(_table(), _table().iloc[:5])
    nan = _table(u=[np.nan] * 6)
    assert first_difference(nan, nan.copy()) is None


@pytest.fixture(scope="module")
def smoke_config(smoke_run):
    return load_config_file(smoke_run / "config" / "smoke.yaml")


@pytest.fixture(scope="module")
def host_libraries(smoke_run, smoke_config, tmp_path_factory):
    """The host library of each network with firmware in the smoke run, float and Q15: {(model, fixed): path}."""
    out = {}
    for model in smoke_config["firmware"]["models"]:
        gen = smoke_run / "results" / "firmware" / model / "gen"
        for fixed in (False, True):
            folder = tmp_path_factory.mktemp(f"host-{model}-{'q15' if fixed else 'f32'}")
            out[model, fixed] = build_native_library(smoke_run / "firmware", gen, folder, fixed=fixed)
    return out


@pytest.fixture(scope="module")
def host_firmware(host_libraries):
    return {key: HostFirmware(path) for key, path in host_libraries.items()}


@pytest.mark.parametrize("campaign", HIL_CAMPAIGNS)
def test_a_hil_campaign_flown_with_the_host_build_gives_the_rows_of_the_image_under_qemu(
        smoke_run, smoke_config, host_firmware, campaign):
    spec = smoke_config["campaigns"][campaign]
    assert spec["source"] == "hil"
    firmware = host_firmware[spec["model"], spec["controller"] == "nnq"]
    backoff = read_backoff(smoke_run / "results" / "verification" / "psat.json") if spec["eta"] == "backoff" else None
    for shard in range(spec["shards"]):
        native = simulate_shard_with(smoke_config, campaign, shard, lambda draw, x0_hat: NativeFeedback(firmware,
                                                                                                         x0_hat),
                                     backoff)
        qemu = pd.read_parquet(smoke_run / "results" / "campaigns" / campaign / f"shard-{shard}.parquet")
        assert len(qemu) > 0 and (qemu["status"] == "ok").any()
        assert first_difference(native, qemu) is None, f"{campaign} shard {shard}: {first_difference(native, qemu)}"


@pytest.mark.parametrize("campaign", HIL_CAMPAIGNS)
def test_the_c_loop_gives_the_rows_of_the_image_under_qemu(smoke_run, smoke_config, host_libraries, campaign):
    spec = smoke_config["campaigns"][campaign]
    library = host_libraries[spec["model"], spec["controller"] == "nnq"]
    backoff = read_backoff(smoke_run / "results" / "verification" / "psat.json") if spec["eta"] == "backoff" else None
    for shard in range(spec["shards"]):
        native = simulate_shard_natively(smoke_config, campaign, shard, library, backoff)
        qemu = pd.read_parquet(smoke_run / "results" / "campaigns" / campaign / f"shard-{shard}.parquet")
        assert first_difference(native, qemu) is None, f"{campaign} shard {shard}: {first_difference(native, qemu)}"
        assert (native["solve_s"][native["ctrl"]] > 0).all() and (native["solve_s"][~native["ctrl"]] == 0).all()


def test_the_c_loop_names_the_run_and_step_the_firmware_or_the_plant_fails_at(smoke_config, host_libraries):
    """A measurement noise that throws y beyond the firmware's range at run 1, step 7, and a non-finite one: the
    loop stops there and says so; a run of NaN noise from the first step on fails at step 0."""
    loop = NativeLoop(next(iter(host_libraries.values())), kite_model(smoke_config), smoke_config["sim"]["t_e"],
                      smoke_config["sim"]["plant_substeps"])
    boxes = DrawBoxes.from_config(smoke_config["draws"])
    draws = [draw_run(smoke_config["seed"], "test", run, boxes) for run in (4, 5)]
    timing = LoopTiming.from_seconds(smoke_config["sim"]["t_e"], 1.0, 0.15)
    metas = [{"campaign": "probe", "eta": 0.0, "controller": "nn:probe"}] * 2
    x0_hats = np.array([[*d.x0, 5.0, 10.0] for d in draws])

    class Noisy:  # a draw whose measurement noise is given
        def __init__(self, draw, noise):
            self._draw, self._noise = draw, noise

        def __getattr__(self, name):
            return getattr(self._draw, name)

        def measurement_noise(self, n):
            return self._noise[:n]

    assert len(loop.fly(draws, x0_hats, timing, 0.01, metas)) == 2
    wild = np.zeros((timing.n_steps, 2))
    wild[7, 1] = 2000.0
    with pytest.raises(ValueError, match="run 5, step 7: the measurement lies beyond"):
        loop.fly([draws[0], Noisy(draws[1], wild)], x0_hats, timing, 1.0, metas)
    with pytest.raises(ValueError, match="run 4, step 0: the measurement is not finite"):
        loop.fly([Noisy(draws[0], np.full((timing.n_steps, 2), np.nan)), draws[1]], x0_hats, timing, 1.0, metas)
    with pytest.raises(ValueError, match="run 5, step 7: the measurement lies beyond"):
        loop.fly_frame([draws[0], Noisy(draws[1], wild)], x0_hats, timing, 1.0, metas)


def _probe_runs(config: dict) -> tuple[list, np.ndarray, LoopTiming, list[dict]]:
    """Three runs of the test draw set, 6 s each at t_c = 0.15 s, with their initial estimates and settings."""
    boxes, ekf = DrawBoxes.from_config(config["draws"]), config["ekf"]
    draws = [draw_run(config["seed"], "test", run, boxes) for run in (0, 3, 8)]
    x0_hats = np.stack([initial_estimate(d, ekf["P0"], ekf["E0_init"], ekf["v0_init"]) for d in draws])
    metas = [{"campaign": "probe", "eta": eta, "controller": "nn:probe"} for eta in (0.0, 2.5, 5.0)]
    return draws, x0_hats, LoopTiming.from_seconds(config["sim"]["t_e"], 6.0, 0.15), metas


def _native_loop(config: dict, library) -> NativeLoop:
    return NativeLoop(library, kite_model(config), config["sim"]["t_e"], config["sim"]["plant_substeps"])


def test_the_c_loops_thrust_and_height_are_the_plants(smoke_config, host_libraries):
    """The thrust and height the loop evaluates in C are true_thrust_and_height's at the rows' states, inputs, E0 and
    v0, to the bit."""
    loop = _native_loop(smoke_config, next(iter(host_libraries.values())))
    draws, x0_hats, timing, metas = _probe_runs(smoke_config)
    rows = pd.concat(loop.fly(draws, x0_hats, timing, 0.01, metas), ignore_index=True)
    thrust_n, height = true_thrust_and_height(loop.model, rows[["theta", "phi", "psi"]].to_numpy(),
                                              rows["u"].to_numpy(), rows["E0"].to_numpy(), rows["v0"].to_numpy())
    plant = pd.DataFrame({"thrust_kN": thrust_n / 1e3, "height_m": height})
    assert first_difference(rows[["thrust_kN", "height_m"]], plant) is None


def test_the_c_loops_table_of_a_shard_is_its_tables_of_the_runs_concatenated(smoke_config, host_libraries):
    """NativeLoop.fly_frame's one table is pd.concat of fly's tables of the runs (ignore_index): the columns, their
    order and dtypes, the index and every value to the bit but solve_s (the loop's wall time, shared out over the
    controller rows)."""
    loop = _native_loop(smoke_config, next(iter(host_libraries.values())))
    draws, x0_hats, timing, metas = _probe_runs(smoke_config)
    shard = loop.fly_frame(draws, x0_hats, timing, 0.01, metas)
    runs = pd.concat(loop.fly(draws, x0_hats, timing, 0.01, metas), ignore_index=True)
    pd.testing.assert_frame_equal(shard.drop(columns="solve_s"), runs.drop(columns="solve_s"), check_exact=True)
    assert first_difference(shard, runs) is None, first_difference(shard, runs)
    ctrl = shard["ctrl"].to_numpy()
    assert (shard["solve_s"][ctrl] > 0).all() and (shard["solve_s"][~ctrl] == 0).all()
    with pytest.raises(ValueError, match="no runs to fly"):
        loop.fly_frame([], x0_hats[:0], timing, 0.01, [])


def test_loops_on_an_equal_kite_share_one_set_up(smoke_config, host_libraries):
    """A second loop on the same library and an equal kite (a new model object, as each shard makes) compiles and
    loads nothing: it shares the first one's plant functions and library; a library without the loop is named."""
    library = next(iter(host_libraries.values()))
    first = _native_loop(smoke_config, library)
    compiles = compiled.COMPILE_COUNT
    second = _native_loop(smoke_config, library)
    assert compiled.COMPILE_COUNT == compiles
    assert second._plant is first._plant and second._thrust_height is first._thrust_height
    assert second._lib is first._lib
    with pytest.raises(ValueError, match="has no native_fly_runs: build the host library with build_native_library"):
        _native_loop(smoke_config, first._plant.library._name)  # a library, but not the loop's


def test_the_cached_library_is_built_once_per_network_and_build_and_equals_a_fresh_one(smoke_run, smoke_config,
                                                                                      host_libraries, tmp_path):
    """The shards' library comes from the cache: a second call returns the same file without building it; the Q15
    build, another network's sources or a changed generated file are other keys; the cached library flies the rows
    of a freshly built one."""
    model = smoke_config["firmware"]["models"][0]
    firmware, gen = smoke_run / "firmware", smoke_run / "results" / "firmware" / model / "gen"
    first = cached_native_library(firmware, gen, root=tmp_path / "cache")
    built_at = first.stat().st_mtime_ns
    assert cached_native_library(firmware, gen, root=tmp_path / "cache") == first
    assert first.stat().st_mtime_ns == built_at  # reused, not rebuilt
    assert native_library_key(firmware, gen, fixed=True) != native_library_key(firmware, gen)
    assert not list(first.parent.glob(".build-*"))  # the build folder is gone
    changed = tmp_path / "gen"
    shutil.copytree(gen, changed)
    (changed / "nn_weights.h").write_text((changed / "nn_weights.h").read_text() + "\n/* another network */\n")
    assert native_library_key(firmware, changed) != native_library_key(firmware, gen)
    draws, x0_hats, timing, metas = _probe_runs(smoke_config)
    tables = [_native_loop(smoke_config, lib).fly_frame(draws, x0_hats, timing, 0.01, metas)
              for lib in (first, host_libraries[model, False])]
    assert first_difference(*tables) is None, first_difference(*tables)


def test_a_measurement_the_firmware_refuses_is_refused(host_firmware):
    firmware = next(iter(host_firmware.values()))
    feedback = NativeFeedback(firmware, [0.6, 0.1, 0.3, 5.0, 10.0])
    assert feedback.step(np.array([0.6, 0.1]), 0, True).status == "ok"
    with pytest.raises(ValueError, match="beyond"):
        feedback.step(np.array([0.6, 1000.5]), 1, False)
    with pytest.raises(ValueError, match="not finite as a float"):
        feedback.step(np.array([1e39, 0.1]), 1, False)  # finite as a double, infinite as the frame's float
    with pytest.raises(ValueError, match="x0_hat must be finite"):
        NativeFeedback(firmware, [0.6, np.nan, 0.3, 5.0, 10.0])


@pytest.mark.slow
def test_the_benchmark_measures_the_three_loops_and_checks_the_native_one_against_qemu(tmp_path):
    """``make bench``'s native benchmark on the smoke config: the three loops' rates, the native loop's ratios and its
    target, and the native tables equal to the HIL ones (it exits naming the first difference otherwise)."""
    import json

    from conftest import REPO
    from towkite.tools.bench_native import TARGET_NATIVE_OVER_LOCKSTEP, main

    out = tmp_path / "native.json"
    result = main(["--config", str(REPO / "config" / "smoke.yaml"), "--out", str(out), "--runs", "3", "--hil-runs",
                   "2", "--rounds", "2", "--duration", "1.5"])
    assert json.loads(out.read_text())["native_equals_semihost"] is True and result["first_difference"] is None
    rates = result["run_steps_per_s"]
    assert set(rates) == {"native", "lockstep", "semihost"} and all(v > 0 for v in rates.values())
    assert result["native_over_lockstep"] == rates["native"] / rates["lockstep"]
    assert result["meets_target"] == (result["native_over_lockstep"] >= TARGET_NATIVE_OVER_LOCKSTEP)
    assert len(result["seconds"]["native"]) == len(result["seconds"]["lockstep"]) == 2

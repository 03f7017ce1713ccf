"""Closed loop and campaign shards with a cheap stub controller (no NMPC): time grid, rows, ZOH, u_prev, status."""

from __future__ import annotations

import contextlib
import copy
import math
import warnings

import numpy as np
import pandas as pd
import pytest
import yaml

import towkite.campaign as campaign_mod
from conftest import REPO
from towkite.campaign import CampaignSpec, check_campaigns, simulate_shard, worst_runs
from towkite.model import KiteModel, wrap_angle
from towkite.sim.closed_loop import (
    COLUMNS,
    HostFeedback,
    LoopTiming,
    initial_estimate,
    run_frame,
    runs_frame,
    simulate_run,
)
from towkite.sim.control import ControlOutcome, Fallback, SolveStatus
from towkite.sim.draws import DrawBoxes, draw_run
from towkite.sim.ekf import KiteEKF
from towkite.sim.plant import KitePlant

#: The data contract (docs/design.md), in the order of its table (written out here, not imported, so a drift in
#: COLUMNS shows).
DESIGN_COLUMNS = [
    "campaign", "run", "t",
    "theta", "phi", "psi",
    "theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat",
    "y_theta", "y_phi",
    "u", "u_prev",
    "ctrl",
    "E0", "v0",
    "v_m", "v_A", "v_f", "v_off", "eta", "t_c", "noise_std", "controller", "seed",
    "thrust_kN", "height_m",
    "solve_s", "status",
]

SMOKE = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
EKF_CFG = SMOKE["ekf"]
T_E = SMOKE["sim"]["t_e"]
SUBSTEPS = SMOKE["sim"]["plant_substeps"]
FAIL_STATUS = "Maximum_Iterations_Exceeded|fallback:prev_plan"


class StubController:
    """Figure-eight heading law on the estimate (keeps the kite flying for 70 s), with bookkeeping.

    Each call's input carries a small call-dependent offset so that consecutive calls never return the
    same value (holding and u_prev are then visible in the data). Call ``fail_call`` reports a failure
    status and ``acceptable_call`` the acceptable status; ``solve_s`` is the call number in ms.
    """

    def __init__(self, fail_call=5, acceptable_call=7):
        self.fail_call, self.acceptable_call = fail_call, acceptable_call
        self.etas_seen = []  # η at the first call of each run, kept across resets
        self.reset()

    def reset(self):
        self.calls, self.side, self.eta = [], 1, None

    def control(self, x_hat, u_prev):
        c = len(self.calls)
        if c == 0:
            self.etas_seen.append(self.eta)
        if x_hat[1] < -0.4:
            self.side = -1
        elif x_hat[1] > 0.4:
            self.side = 1
        u = float(np.clip(8.0 * wrap_angle(1.2 * self.side - x_hat[2]), -9.9, 9.9)) + 1e-3 * (c % 7 + 1)
        status = (SolveStatus.MAXIMUM_ITERATIONS_EXCEEDED if c == self.fail_call else
                  SolveStatus.ACCEPTABLE if c == self.acceptable_call else SolveStatus.OK)
        self.calls.append({"x_hat": np.array(x_hat, copy=True), "u_prev": u_prev, "u": u, "eta": self.eta})
        return ControlOutcome(u=u, status=status, solve_s=1e-3 * (c + 1),
                              fallback=None if status.succeeded else Fallback.PREV_PLAN)


def _run(duration=70.0, t_c=0.15, noise_std=0.01, run=4, draw_set="test"):
    model = KiteModel()
    draw = draw_run(SMOKE["seed"], draw_set, run, DrawBoxes.from_config(SMOKE["draws"]))
    timing = LoopTiming.from_seconds(T_E, duration, t_c)
    x0_hat = initial_estimate(draw, EKF_CFG["P0"], EKF_CFG["E0_init"], EKF_CFG["v0_init"])
    stub = StubController()
    ekf = KiteEKF(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x0_hat)
    frame = simulate_run(model, draw, HostFeedback(ekf, stub), timing, noise_std, SUBSTEPS,
                         {"campaign": "unit", "eta": 1.5, "controller": "stub"})
    return frame, stub, draw, timing, x0_hat


@pytest.fixture(scope="module")
def run70():
    return _run()


# ---------------------------------------------------------------------------- time grid

def test_loop_timing_70s_at_150ms():
    timing = LoopTiming.from_seconds(0.05, 70.0, 0.15)  # 0.15 / 0.05 = 2.9999999999999996 in floats
    assert (timing.n_steps, timing.control_every) == (1400, 3)
    assert timing.t_c == pytest.approx(0.15, abs=1e-15)
    assert len(range(0, timing.n_steps, timing.control_every)) == 467


@pytest.mark.parametrize("t_c, every, calls", [(0.1, 2, 700), (0.05, 1, 1400), (0.3, 6, 234)])
def test_loop_timing_other_periods(t_c, every, calls):
    timing = LoopTiming.from_seconds(0.05, 70.0, t_c)
    assert timing.control_every == every and len(range(0, timing.n_steps, every)) == calls


def test_run_has_1400_rows_and_467_controller_calls(run70):
    frame, stub, _, _, _ = run70
    assert len(frame) == 1400
    assert int(frame["ctrl"].sum()) == 467 == len(stub.calls)
    k = np.arange(1400)
    np.testing.assert_array_equal(frame["ctrl"].to_numpy(), k % 3 == 0)
    # time from the integer counter: t = k · t_e exactly, covering [0, 70)
    np.testing.assert_array_equal(frame["t"].to_numpy(), k * 0.05)
    assert frame["t"].iloc[-1] < 70.0


@pytest.mark.parametrize("t_e, duration, t_c, key", [
    (0.05, 70.0, 0.12, "t_c"),      # 2.4 steps
    (0.05, 70.0, 0.025, "t_c"),     # shorter than t_e
    (0.05, 70.0, 0.0, "t_c"),
    (0.05, 70.01, 0.15, "duration"),
    (0.0, 70.0, 0.15, "t_e"),
])
def test_timing_not_a_multiple_of_t_e_raises(t_e, duration, t_c, key):
    with pytest.raises(ValueError, match=key):
        LoopTiming.from_seconds(t_e, duration, t_c)


# ---------------------------------------------------------------------------- rows

def test_columns_exactly_design_section_3(run70):
    frame = run70[0]
    assert list(frame.columns) == DESIGN_COLUMNS
    assert COLUMNS == DESIGN_COLUMNS
    assert frame["ctrl"].dtype == bool
    assert frame["seed"].dtype == np.int64


def test_run_settings_columns(run70):
    frame, _, draw, _, _ = run70
    const = {"campaign": "unit", "run": 4, "E0": draw.E0, "v_m": draw.wind.v_m, "v_A": draw.wind.v_A,
             "v_f": draw.wind.v_f, "v_off": draw.wind.v_off, "eta": 1.5, "noise_std": 0.01,
             "controller": "stub", "seed": draw.seed}
    for col, value in const.items():
        assert (frame[col] == value).all(), col
    assert np.allclose(frame["t_c"], 0.15, rtol=0, atol=1e-15)
    np.testing.assert_allclose(frame["v0"], draw.wind.speed(frame["t"].to_numpy()), rtol=1e-15)


def test_input_is_held_between_controller_calls(run70):
    frame, stub, _, _, _ = run70
    u = frame["u"].to_numpy()
    call_rows = np.flatnonzero(frame["ctrl"].to_numpy())
    np.testing.assert_array_equal(u[call_rows], [c["u"] for c in stub.calls])
    latest_call = np.maximum.accumulate(np.where(frame["ctrl"].to_numpy(), np.arange(len(u)), 0))
    np.testing.assert_array_equal(u, u[latest_call])
    assert np.all(np.diff(u[call_rows]) != 0)  # the check above is not vacuous


def test_u_prev_is_the_input_applied_before_the_latest_call(run70):
    frame, stub, _, _, _ = run70
    u, u_prev = frame["u"].to_numpy(), frame["u_prev"].to_numpy()
    ctrl = frame["ctrl"].to_numpy()
    call_rows = np.flatnonzero(ctrl)
    # first call: u_prev = 0; later calls: the input applied on the step before the call
    assert u_prev[0] == 0.0 and stub.calls[0]["u_prev"] == 0.0
    np.testing.assert_array_equal(u_prev[call_rows[1:]], u[call_rows[1:] - 1])
    # what the controller was given is what the row records
    np.testing.assert_array_equal(u_prev[call_rows], [c["u_prev"] for c in stub.calls])
    # between calls u_prev stays that of the latest call
    latest_call = np.maximum.accumulate(np.where(ctrl, np.arange(len(u)), 0))
    np.testing.assert_array_equal(u_prev, u_prev[latest_call])


def test_failure_status_and_solve_time_recorded(run70):
    frame, stub, _, _, _ = run70
    calls = frame[frame["ctrl"]].reset_index(drop=True)
    assert calls.loc[stub.fail_call, "status"] == FAIL_STATUS
    assert calls.loc[stub.acceptable_call, "status"] == "acceptable"
    others = calls.drop(index=[stub.fail_call, stub.acceptable_call])
    assert (others["status"] == "ok").all()
    assert (frame.loc[~frame["ctrl"], "status"] == "").all()
    np.testing.assert_allclose(calls["solve_s"], 1e-3 * (np.arange(467) + 1), rtol=1e-15)
    assert (frame.loc[~frame["ctrl"], "solve_s"] == 0).all()
    # the input of the failed call is what was applied (the controller's fallback), not something else
    assert calls.loc[stub.fail_call, "u"] == stub.calls[stub.fail_call]["u"]


def test_controller_sees_the_estimate_after_the_update(run70):
    frame, stub, _, _, _ = run70
    est = frame.loc[frame["ctrl"], ["theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat"]].to_numpy()
    np.testing.assert_array_equal(est, np.array([c["x_hat"] for c in stub.calls]))


def test_plant_replay_reproduces_the_true_state(run70):
    """x_{k+1} = plant(x_k, u_k, k): the row's u is the input applied on [t, t + t_e) — bit for bit."""
    frame, _, draw, timing, _ = run70
    plant = KitePlant(KiteModel(), T_E, SUBSTEPS, draw.E0, draw.wind)
    states = frame[["theta", "phi", "psi"]].to_numpy()
    u = frame["u"].to_numpy()
    np.testing.assert_array_equal(states[0], draw.x0)
    x = draw.x0.copy()
    for k in range(timing.n_steps - 1):
        x = plant.step(x, u[k], k)
        np.testing.assert_array_equal(x, states[k + 1])


def test_measurement_and_ekf_replay(run70):
    """y_k = x_k[:2] + σ·noise_k exactly; the estimate is update(y_0), then predict(u_{k−1}) + update(y_k)."""
    frame, _, draw, timing, x0_hat = run70
    noise = 0.01 * draw.measurement_noise(timing.n_steps)
    y = frame[["y_theta", "y_phi"]].to_numpy()
    np.testing.assert_array_equal(y, frame[["theta", "phi"]].to_numpy() + noise)
    ekf = KiteEKF(KiteModel(), T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x0_hat)
    est = frame[["theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat"]].to_numpy()
    u = frame["u"].to_numpy()
    for k in range(200):
        if k > 0:
            ekf.predict(u[k - 1])
        ekf.update(y[k])
        np.testing.assert_array_equal(ekf.x, est[k])


def test_initial_estimate_is_truth_plus_scaled_noise(run70):
    _, _, draw, _, x0_hat = run70
    np.testing.assert_allclose(x0_hat[:3], draw.x0 + np.sqrt(np.array(EKF_CFG["P0"][:3])) * draw.ekf_x0_noise,
                               rtol=0, atol=1e-15)
    assert x0_hat[3] == EKF_CFG["E0_init"] and x0_hat[4] == EKF_CFG["v0_init"]


def test_thrust_and_height_columns_from_true_state(run70):
    """Hand-computed eq. (11h) with β = 0 and eq. (13) at a few rows (true E0, v0(t) and the row's u)."""
    frame, _, draw, _, _ = run70
    for i in (0, 1, 2, 500, 1399):
        r = frame.iloc[i]
        E = draw.E0 - 0.028 * r["u"] ** 2
        v0 = draw.wind.v_m + draw.wind.v_A * math.sin(2 * math.pi * draw.wind.v_f * r["t"] + draw.wind.v_off)
        t_f = 0.5 * v0**2 * 300.0 * math.cos(r["theta"]) ** 3 * (E + 1) * math.sqrt(E**2 + 1)
        assert r["thrust_kN"] == pytest.approx(t_f / 1e3, rel=1e-12)
        assert r["height_m"] == pytest.approx(400 * math.sin(r["theta"]) * math.cos(r["phi"]), rel=1e-12)
    assert (frame["height_m"] > 100).all() and (frame["thrust_kN"] > 0).all()  # the stub keeps it flying


@contextlib.contextmanager
def _text_as_object():
    """pandas set to keep text as Python objects (its behaviour before its str dtype), or a skip where it cannot."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*'future.infer_string' option is deprecated")
        try:
            pd.get_option("future.infer_string")
        except pd.errors.OptionError:
            pytest.skip("this pandas always infers its str dtype for text")
        with pd.option_context("future.infer_string", False):
            yield


@pytest.mark.parametrize("text", ["inferred", "object"])
def test_the_table_of_several_runs_is_their_tables_concatenated(text):
    """runs_frame is pd.concat of each run's run_frame (ignore_index): the columns, their order and dtypes, the index
    and every value, floats to the bit; solve_s per run or shared; text as pandas makes it either way."""
    boxes = DrawBoxes.from_config(SMOKE["draws"])
    draws = [draw_run(SMOKE["seed"], "test", run, boxes) for run in (2, 5, 9)]
    timing = LoopTiming.from_seconds(T_E, 1.0, 0.15)
    runs, n = len(draws), timing.n_steps
    rng = np.random.default_rng(3)
    state, est, ys = (rng.standard_normal((runs, n, width)) for width in (3, 5, 2))
    u, u_prev, solve_s, thrust_n, height = (rng.standard_normal((runs, n)) for _ in range(5))
    u[0, 1] = -0.0
    ctrl = np.arange(n) % timing.control_every == 0
    status = np.where(ctrl, "ok", "").tolist()
    status[3] = FAIL_STATUS
    metas = [{"campaign": "unit", "eta": 1.5, "controller": "stub"}, {"campaign": "unit", "eta": 2, "controller": "nn"},
             {"campaign": "other", "eta": 0.0, "controller": "stub"}]
    with _text_as_object() if text == "object" else contextlib.nullcontext():
        for each_run in (solve_s, solve_s[0]):
            expected = pd.concat([run_frame(d, timing, 0.01, m, state[r], est[r], ys[r], u[r], u_prev[r], ctrl,
                                            np.broadcast_to(each_run, (runs, n))[r], list(status), thrust_n[r],
                                            height[r]) for r, (d, m) in enumerate(zip(draws, metas))],
                                 ignore_index=True)
            got = runs_frame(draws, timing, 0.01, metas, state, est, ys, u, u_prev, ctrl, each_run, status, thrust_n,
                             height)
            pd.testing.assert_frame_equal(got, expected, check_exact=True)
            for c in COLUMNS:
                if expected[c].dtype == np.float64:
                    assert np.array_equal(got[c].to_numpy().view(np.int64), expected[c].to_numpy().view(np.int64)), c
        if text == "object":
            assert got["status"].dtype == object
    with pytest.raises(ValueError, match="at least one run"):
        runs_frame([], timing, 0.01, [], state[:0], est[:0], ys[:0], u[:0], u_prev[:0], ctrl, solve_s[:0], status,
                   thrust_n[:0], height[:0])


def test_noise_std_scales_the_same_draws():
    a = _run(duration=3.0, noise_std=0.0)[0]
    np.testing.assert_array_equal(a[["y_theta", "y_phi"]].to_numpy(), a[["theta", "phi"]].to_numpy())
    with pytest.raises(ValueError, match="noise_std"):
        _run(duration=3.0, noise_std=-0.01)


# ---------------------------------------------------------------------------- campaign shards

@pytest.fixture
def stub_campaign(monkeypatch):
    """Smoke config with a 5-run campaign; the NMPC replaced by StubController (one per shard)."""
    made = []

    def fake(spec, config, model, weights):
        made.append(StubController(fail_call=2, acceptable_call=-1))
        return made[-1]

    monkeypatch.setattr(campaign_mod, "_make_controller", fake)
    cfg = copy.deepcopy(SMOKE)
    base = {"controller": "rnmpc", "t_c": 0.15, "noise_std": 0.01, "runs": 5, "duration": 1.5, "draw_set": "test",
            "role": "test", "source": "host"}
    cfg["campaigns"] = {
        "one": {**base, "eta": 0.0, "shards": 1},
        "three": {**base, "eta": 0.0, "shards": 3},
        "swept": {**base, "eta": {"uniform": [0.0, 10.0]}, "shards": 2},
    }
    return cfg, made


def test_shards_partition_the_runs():
    for runs in (1, 2, 5, 60, 100):
        for shards in range(1, min(runs, 12) + 1):
            spec = CampaignSpec(name="c", controller="rnmpc", eta=0.0, t_c=0.15, noise_std=0.01, runs=runs,
                                duration=1.0, draw_set="d", shards=shards, role="test", source="host")
            got = [r for s in range(shards) for r in spec.shard_runs(s)]
            assert got == list(range(runs))
            sizes = [len(spec.shard_runs(s)) for s in range(shards)]
            assert max(sizes) - min(sizes) <= 1


def test_campaign_runs_do_not_depend_on_sharding(stub_campaign):
    cfg, _ = stub_campaign
    one = simulate_shard(cfg, "one", 0)
    three = pd.concat([simulate_shard(cfg, "three", s) for s in range(3)], ignore_index=True)
    assert list(one.columns) == DESIGN_COLUMNS
    assert sorted(one["run"].unique()) == list(range(5))
    pd.testing.assert_frame_equal(one.drop(columns="campaign"), three.drop(columns="campaign"), check_exact=True)


def test_controller_reset_per_run_and_failure_recorded(stub_campaign):
    cfg, made = stub_campaign
    frame = simulate_shard(cfg, "three", 1)  # runs 1, 2
    assert len(made) == 1
    per_run_calls = frame[frame["ctrl"]].groupby("run")["status"].apply(list)
    for run, statuses in per_run_calls.items():
        # reset before each run: the call counter restarts, so call 2 of *each* run fails
        assert statuses[2] == FAIL_STATUS and statuses.count(FAIL_STATUS) == 1, run
        assert frame.loc[(frame["run"] == run) & frame["ctrl"], "u_prev"].iloc[0] == 0.0


def test_eta_drawn_per_run_reaches_controller_and_rows(stub_campaign):
    cfg, made = stub_campaign
    boxes = DrawBoxes.from_config(cfg["draws"])
    frame = pd.concat([simulate_shard(cfg, "swept", s) for s in range(2)], ignore_index=True)
    for run, eta in frame.groupby("run")["eta"]:
        expected = 10.0 * draw_run(cfg["seed"], "test", run, boxes).eta_unit
        assert eta.nunique() == 1 and eta.iloc[0] == pytest.approx(expected, rel=1e-15)
    # the controller of shard 0 (runs 0, 1) ran each run with that run's η (set after its reset)
    assert made[0].etas_seen == [frame.loc[frame["run"] == r, "eta"].iloc[0] for r in (0, 1)]


def test_worst_runs_ranks_by_dip_with_ties_by_run_index():
    # dips d = η − (min h − 100): run 0 → 1.0, run 1 → 3.0, run 2 → 3.0, run 3 → −5.0 (η differs per run)
    table = pd.DataFrame({"run": [0, 0, 1, 1, 2, 3], "eta": [2.0, 2.0, 0.0, 0.0, 5.0, 0.0],
                          "height_m": [120.0, 101.0, 97.0, 150.0, 102.0, 105.0]})
    assert worst_runs(table, 1, 100.0) == [1]  # tie 1 / 2 at 3.0 m: the smaller index
    assert worst_runs(table, 2, 100.0) == [1, 2]
    assert worst_runs(table, 3, 100.0) == [0, 1, 2]
    with pytest.raises(ValueError, match="cannot select 5 runs from a table of 4"):
        worst_runs(table, 5, 100.0)


def test_selected_runs_refly_the_source_runs_bit_for_bit(stub_campaign):
    cfg, _ = stub_campaign
    cfg["campaigns"]["picked"] = {**cfg["campaigns"]["three"], "runs": 2, "shards": 2, "select": "three"}
    source = pd.concat([simulate_shard(cfg, "three", s) for s in range(3)], ignore_index=True)
    picked = pd.concat([simulate_shard(cfg, "picked", s, runs=[1, 4]) for s in range(2)], ignore_index=True)
    assert sorted(picked["run"].unique()) == [1, 4]
    again = source[source["run"].isin([1, 4])].reset_index(drop=True)
    pd.testing.assert_frame_equal(picked.drop(columns="campaign"), again.drop(columns="campaign"), check_exact=True)
    with pytest.raises(ValueError, match="needs its 2 selected run indices"):
        simulate_shard(cfg, "picked", 0)


@pytest.mark.parametrize("change, message", [
    ({"select": "nowhere"}, "must name another campaign"),
    ({"select": "swept"}, "must share its eta"),
    ({"runs": 5, "shards": 1, "draw_set": "other"}, "must share its draw_set"),
    ({"runs": 9}, "selects 9 runs but three has 5"),
])
def test_a_selection_must_refly_its_source_under_its_conditions(stub_campaign, change, message):
    cfg, _ = stub_campaign
    entries = {**cfg["campaigns"], "picked": {**cfg["campaigns"]["three"], "runs": 2, "shards": 1, "select": "three",
                                              **change}}
    specs = {name: CampaignSpec.from_config(name, entry) for name, entry in entries.items()}
    with pytest.raises(ValueError, match=rf"campaigns\.picked\.select.*{message}"):
        check_campaigns(specs, cfg["sim"]["t_e"])


@pytest.mark.parametrize("change, key", [
    ({"shards": 6}, "shards"),
    ({"controller": "mpc"}, "controller"),
    ({"eta": -1.0}, "eta"),
    ({"eta": "auto"}, "eta"),
    ({"controller": "nn"}, "model"),
])
def test_campaign_spec_rejects_bad_values_naming_the_key(change, key):
    cfg = {"controller": "rnmpc", "eta": 0.0, "t_c": 0.15, "noise_std": 0.01, "runs": 5, "duration": 3.0,
           "draw_set": "test", "shards": 1, "role": "test", "source": "host", **change}
    with pytest.raises(ValueError, match=rf"campaigns\.bad\.{key}"):
        CampaignSpec.from_config("bad", cfg)


# ---------------------------------------------------------------------------- fast path = straightforward path

class _PlainPlant(KitePlant):
    """The plant stepped by the plain CasADi call (argument conversion per call), as before the buffers."""

    def step(self, x, u, k):
        from towkite.sim.plant import plant_step_function

        if not hasattr(self, "_plain"):
            self._plain = plant_step_function(self.model, self.t_e, SUBSTEPS)
        return np.asarray(self._plain(x, u, self.E0, self.time(k), self._wind_vec), dtype=float).ravel()


class _PlainEKF:
    """The EKF written the straightforward way: the plain CasADi call (argument conversion per call) and
    filterpy's Kalman update."""

    def __init__(self, model, t_e, Q, R, P0, x0):
        from towkite.sim.ekf import ekf_transition_jacobian

        self._fF = ekf_transition_jacobian(model, t_e)
        self.x, self.P = np.asarray(x0, dtype=float).copy(), np.diag(P0)
        self.Q, self.R = np.diag(Q), np.diag(R)

    def predict(self, u):
        x_next, F = self._fF(self.x, u)
        self.x = np.asarray(x_next, dtype=float).ravel()
        F = np.asarray(F, dtype=float)
        self.P = F @ self.P @ F.T + self.Q

    def update(self, y):
        from filterpy.kalman import update

        from towkite.sim.ekf import H_MEASURE

        self.x, self.P = update(self.x, self.P, np.asarray(y, dtype=float).reshape(2), self.R, H_MEASURE)


@pytest.mark.parametrize("controller", ["stub", "network"])
def test_closed_loop_equals_the_straightforward_implementation_bit_for_bit(monkeypatch, controller):
    """A 70 s run with the buffered plant and EKF against the plain CasADi calls: every column
    except the wall-clock ``solve_s`` identical to the last bit (the estimate feeds back through the
    controller, so a difference anywhere would grow instead of hiding)."""
    from towkite.policy.controller import NetworkController
    from towkite.policy.network import random_weights

    model = KiteModel()
    draw = draw_run(SMOKE["seed"], "test", 2, DrawBoxes.from_config(SMOKE["draws"]))
    timing = LoopTiming.from_seconds(T_E, 70.0, 0.15)
    x0_hat = initial_estimate(draw, EKF_CFG["P0"], EKF_CFG["E0_init"], EKF_CFG["v0_init"])
    weights = random_weights(seed=3)

    def run(ekf_class):
        ctrl = StubController(fail_call=-1, acceptable_call=-1) if controller == "stub" else NetworkController(weights)
        ekf = ekf_class(model, T_E, EKF_CFG["Q"], EKF_CFG["R"], EKF_CFG["P0"], x0_hat)
        return simulate_run(model, draw, HostFeedback(ekf, ctrl), timing, 0.01, SUBSTEPS,
                            {"campaign": "unit", "eta": 0.0, "controller": controller})

    fast = run(KiteEKF)
    monkeypatch.setattr("towkite.sim.closed_loop.KitePlant", _PlainPlant)
    plain = run(_PlainEKF)
    assert fast["u"].nunique() > 100  # the controller really steers
    pd.testing.assert_frame_equal(fast.drop(columns="solve_s"), plain.drop(columns="solve_s"), check_exact=True)
    for col in ("theta", "phi", "psi", "theta_hat", "phi_hat", "psi_hat", "E0_hat", "v0_hat", "u"):
        assert fast[col].to_numpy().tobytes() == plain[col].to_numpy().tobytes(), col

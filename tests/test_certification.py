"""The certified backoff rule, the certificates and data aggregation (towkite.verify.certified,
towkite.verify.certificates, towkite.sim.control.LabelledController), against known answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from ledgers import ledger_text, spent_row
from towkite.policy.dataset import build_pairs, pool_pairs
from towkite.sim.control import ControlOutcome, Fallback, LabelledController, SolveStatus
from towkite.verify.certificates import certificate, check_fresh_draws
from towkite.verify.certified import certified_backoff, dip_summary, run_dips, scenario_epsilon, tail_dependence
from towkite.verify.ledger import parse_ledger


# ------------------------------------------------------------------------------------- the certified rule
def test_scenario_epsilon_inverts_the_confidence_of_the_sample_maximum():
    for n in (1, 60, 200, 3000):
        eps = scenario_epsilon(n, 0.95)
        assert (1 - eps) ** n == pytest.approx(0.05, rel=1e-12)
    assert scenario_epsilon(200, 0.95) == pytest.approx(0.014867, abs=1e-6)
    assert scenario_epsilon(3000, 0.95) == pytest.approx(9.981e-4, abs=1e-6)
    with pytest.raises(ValueError, match="integer >= 1"):
        scenario_epsilon(0, 0.95)


def test_the_rules_eta_covers_the_stated_quantile_at_its_confidence():
    """Synthetic dips of a known law (exponential, scale 0.7 m, shifted by -1 m): over 2000 seeded trials of
    n = 200 dips, the exceedance probability of the largest dip is at most ε(200, 95 %) in 95 % of the trials.
    Binomial(2000, 0.95) has mean 1900 and sd 9.7: [1867, 1931] is ±3.4 sd; a rule claiming too much (e.g. ε of
    n = 400) or too little (ε of n = 100) falls outside."""
    rng = np.random.default_rng(20190318)
    n, trials, conf = 200, 2000, 0.95
    eps = scenario_epsilon(n, conf)
    covered = 0
    for _ in range(trials):
        dips = -1.0 + rng.exponential(0.7, size=n)
        rule = certified_backoff(dips, margin_m=0.0, grid=1e-9, confidence=conf)
        exceed = np.exp(-(rule.largest_dip_m + 1.0) / 0.7)  # P(d > d_max) under the true law
        covered += exceed <= eps
    assert 1867 <= covered <= 1931, covered


def test_certified_backoff_rounds_the_largest_dip_plus_margin_up_to_the_grid():
    rule = certified_backoff(np.array([0.1, 2.3, 1.0, -5.0]), margin_m=1.0, grid=0.5, confidence=0.95)
    assert rule.largest_dip_m == pytest.approx(2.3) and rule.eta == pytest.approx(3.5)
    assert rule.n_dips == 4 and rule.epsilon == pytest.approx(scenario_epsilon(4, 0.95))
    # exactly on the grid: strictly above (as the paper's rule)
    assert certified_backoff(np.array([2.5]), 1.0, 0.5, 0.95).eta == pytest.approx(4.0)
    # no run came near the limit: the first grid step
    assert certified_backoff(np.array([-30.0]), 1.0, 0.5, 0.95).eta == pytest.approx(0.5)
    with pytest.raises(ValueError, match="margin_m"):
        certified_backoff(np.array([1.0]), -1.0, 0.5, 0.95)


def test_run_dips_is_eta_minus_robustness():
    assert run_dips(np.array([0.0, 5.0]), np.array([-2.0, 4.5])).tolist() == [2.0, 0.5]
    with pytest.raises(ValueError, match="non-finite"):
        run_dips(np.array([0.0]), np.array([np.nan]))


def test_tail_check_finds_a_dependence_on_eta_and_none_where_there_is_none():
    rng = np.random.default_rng(1)
    eta = np.r_[np.zeros(100), rng.uniform(0, 10, 100)]
    flat = tail_dependence(rng.normal(-3, 1, 200), eta, 0.8)
    assert flat.fisher_pvalue > 0.05 and flat.ks_pvalue > 0.05
    assert flat.verdict().startswith("no dependence")
    assert flat.verdict().startswith("no dependence")
    grows = tail_dependence(rng.normal(-3, 1, 200) + 0.5 * eta, eta, 0.8)
    assert grows.fisher_pvalue < 1e-6 and grows.verdict().startswith("a dependence of the dips on η is detected")
    assert grows.low_eta_runs + grows.high_eta_runs == 100  # the swept runs
    # a dependence inside the sweep alone (the η = 0 runs look like the whole sweep): the trend test sees it
    inside = rng.normal(-3, 1, 200) + np.where(eta > 5.0, 0.8, np.where(eta > 0.0, -0.8, 0.0))
    check = tail_dependence(inside, eta, 0.8)
    assert check.spearman_pvalue < 0.05 and check.verdict().startswith("a dependence")


def test_dip_summary_counts_violations_against_the_eta_flown():
    out = dip_summary(np.array([1.0, 4.2, 3.9, -2.0]), eta=4.0)
    assert out["violated"] == 1 and out["worst_dip_m"] == pytest.approx(4.2) and out["runs"] == 4


# ------------------------------------------------------------------------------------------ certificates
def _table(n_runs: int, n_violating: int, steps: int = 5) -> pd.DataFrame:
    rows = []
    for run in range(n_runs):
        low = 99.0 if run < n_violating else 104.0
        rows += [{"run": run, "t": 0.05 * k, "height_m": 120.0 if k else low, "eta": 4.0} for k in range(steps)]
    return pd.DataFrame(rows)


SPEC = {"controller": "nn", "model": "deployed", "source": "host", "t_c": 0.15, "noise_std": 0.01,
        "duration": 0.25, "draw_set": "cert_host", "runs": 1000, "eta": "backoff"}


@pytest.mark.parametrize("runs, violating, delta, passed", [(1000, 4, 0.05, True), (1000, 5, 0.05, False),
                                                            (300, 0, 0.05, True), (300, 1, 0.05, False),
                                                            (1000, 1, 0.0025, True), (1000, 2, 0.0025, False)])
def test_a_certificate_passes_iff_its_clopper_pearson_bound_reaches_the_target(runs, violating, delta, passed):
    cert = certificate("host", {**SPEC, "runs": runs}, _table(runs, violating), h_min=100.0, delta=delta,
                       target=0.99, n_steps=5, t_e=0.05, eta=4.0, campaign="cert_host")
    k = runs - violating
    expected = delta ** (1 / runs) if k == runs else stats.beta.ppf(delta, k, runs - k + 1)
    assert cert["p_sat_lower"] == pytest.approx(expected, rel=1e-12)
    assert cert["passed"] is passed and cert["satisfied"] == k and cert["confidence"] == 1 - delta


def test_a_certificate_refuses_a_table_of_another_run_count():
    with pytest.raises(ValueError, match="fixed before it runs"):
        certificate("host", SPEC, _table(999, 0), h_min=100.0, delta=0.05, target=0.99, n_steps=5,
                    t_e=0.05, eta=4.0, campaign="cert_host")


CAMPAIGNS = {
    "train_eta0": {"draw_set": "train_eta0", "role": "train"},
    "eta_sweep": {"draw_set": "eta_sweep", "role": "sweep"},
    "val": {"draw_set": "validation", "role": "validation"},
    "test_rnmpc_eta": {"draw_set": "test", "role": "test"},
    "cert_host": {**SPEC, "draw_set": "cert_host", "role": "certificate"},
    "cert_hil": {**SPEC, "source": "hil", "runs": 300, "draw_set": "cert_hil", "role": "certificate"},
}
CERTS = {"host": {"campaign": "cert_host", "target": 0.99}, "hil": {"campaign": "cert_hil", "target": 0.99}}
FAMILY = {"name": "family-1", "delta": 0.0025, "budget": 20}
LEDGER = parse_ledger(ledger_text([spent_row(1, "guarantee")]))


def _check(campaigns=CAMPAIGNS, ledger=LEDGER, certs=CERTS):
    check_fresh_draws(certs, campaigns, ["train_eta0", "eta_sweep"], ledger, FAMILY)


def test_fresh_draws_are_accepted():
    _check()


@pytest.mark.parametrize("draw_set, used_by", [
    ("train_eta0", "campaign train_eta0 (role train)"),
    ("eta_sweep", "campaign eta_sweep (role sweep)"),
    ("validation", "campaign val (role validation)"),
    ("guarantee", "is spent: <ledger> row 1"),
    ("cert_hil", "certificate hil: draw set 'cert_hil' is also certificate host's"),
])
def test_a_certificate_refuses_draws_that_training_selection_or_another_certificate_used(draw_set, used_by):
    campaigns = {**CAMPAIGNS, "cert_host": {**CAMPAIGNS["cert_host"], "draw_set": draw_set}}
    with pytest.raises(ValueError, match="nothing else has seen") as err:
        _check(campaigns)
    assert used_by in str(err.value) and "a draw set of its own" in str(err.value)


def test_any_other_campaign_spends_a_draw_set_whatever_its_role():
    for role in ("test", "guarantee"):
        campaigns = {**CAMPAIGNS, "other": {"draw_set": "cert_host", "role": role}}
        with pytest.raises(ValueError, match=f"campaign other \\(role {role}\\)"):
            _check(campaigns)


def test_a_plain_bound_is_not_a_certificate():
    """The RNMPC's Table II runs (role test) cannot be a certificate, fresh or not: they are a plain bound."""
    with pytest.raises(ValueError, match="has role 'test', not certificate; .* plain bound"):
        _check(certs={**CERTS, "rnmpc": {"campaign": "test_rnmpc_eta", "target": 0.95}})


# --------------------------------------------------------------------------------- data aggregation
class _Fixed:
    """A controller returning a fixed input and counting its calls."""

    def __init__(self, u: float, status: SolveStatus = SolveStatus.OK, fallback: Fallback | None = None) -> None:
        self.u, self.status, self.fallback, self.calls, self.eta, self.resets = u, status, fallback, [], 0.0, 0

    def control(self, x_hat, u_prev):
        self.calls.append((x_hat.copy(), u_prev))
        return ControlOutcome(self.u, self.status, 1e-3, self.fallback)

    def reset(self):
        self.resets += 1


def test_the_actor_flies_and_the_labeller_labels_the_same_estimate():
    actor, labeller = _Fixed(1.5), _Fixed(-2.0, SolveStatus.MAXIMUM_ITERATIONS_EXCEEDED, Fallback.PREV_PLAN)
    ctrl = LabelledController(actor, labeller)
    ctrl.eta = 3.5
    x = np.array([0.6, 0.1, 0.2, 5.0, 10.0])
    out = ctrl.control(x, 0.25)
    assert out.u == 1.5 and labeller.eta == 3.5
    assert np.array_equal(labeller.calls[0][0], x) and labeller.calls[0][1] == 0.25
    labels = ctrl.take_labels()
    assert [(lab.u, lab.status) for lab in labels] == [(-2.0, "Maximum_Iterations_Exceeded|fallback:prev_plan")]
    assert ctrl.take_labels() == []
    ctrl.reset()
    assert actor.resets == labeller.resets == 1


def _frame(campaign: str, u, u_label=None, label_status=None):
    n = len(u)
    frame = pd.DataFrame({"campaign": campaign, "run": 0, "ctrl": True, "status": "ok", "u": u,
                          "theta_hat": np.linspace(0.5, 0.6, n), "phi_hat": 0.0, "psi_hat": 0.1, "u_prev": 0.0})
    if u_label is not None:
        frame = frame.assign(u_label=u_label, label_status=label_status)
    return frame


def test_a_labelled_table_trains_on_its_labels_and_skips_failed_labels():
    labelled = _frame("dagger_1", [9.0, 9.0, 9.0], [1.0, 2.0, 3.0], ["ok", "Infeasible|fallback:prev_plan", "ok"])
    pairs = build_pairs(labelled, "x3")
    assert pairs.u.tolist() == [1.0, 3.0] and pairs.n_excluded_failed == 1
    pooled = pool_pairs([build_pairs(_frame("train_eta", [0.5, 0.6]), "x3"), pairs])
    assert pooled.u.tolist() == [0.5, 0.6, 1.0, 3.0]
    assert sorted(set(pooled.group)) == ["dagger_1/0", "train_eta/0"] and pooled.n_excluded_failed == 1


def test_the_certification_campaigns_must_fit_their_purpose():
    import copy
    from pathlib import Path

    import yaml

    from towkite.verify.certificates import check_certification

    smoke = yaml.safe_load((Path(__file__).parents[1] / "config" / "smoke.yaml").read_text())
    check_certification(smoke)
    cases = [
        (("campaigns", "cert_host", "model"), "nn_eta", "not the deployed firmware.primary_model = 'nn_eta_d2'"),
        (("campaigns", "val_nn_eta", "eta"), {"uniform": [0.0, 5.0]},
         "validation campaign val_nn_eta: eta must be one"),
        (("verification", "certified", "dip_campaigns"), ["train_eta0", "test_rnmpc_eta"],
         "test_rnmpc_eta must be an RNMPC campaign with a fixed or drawn η"),
        (("verification", "certified", "dip_campaigns"), ["nn_eta0_tc150"], "nn_eta0_tc150 must be an RNMPC campaign"),
        # nn_eta_d2 was fine-tuned (through nn_eta_d1) on dagger_2, which re-flies runs of the `validation` draws
        (("campaigns", "val_nn_eta_d2", "draw_set"), "validation",
         "validation campaign val_nn_eta_d2: network nn_eta_d2 was trained on draw set 'validation' (campaign "
         "dagger_2)"),
        (("campaigns", "val_nn_eta_d1", "draw_set"), "dagger_1",
         "network nn_eta_d1 was trained on draw set 'dagger_1'"),
    ]
    for (section, *keys), value, message in cases:
        cfg = copy.deepcopy(smoke)
        node = cfg[section]
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value
        with pytest.raises(ValueError, match="do not fit") as err:
            check_certification(cfg)
        assert message in str(err.value)


def test_failed_labels_count_against_the_failure_budget():
    from towkite.sim.records import FailureBudgetExceeded, check_failure_budget

    frame = pd.DataFrame({"ctrl": [True] * 10, "status": ["ok"] * 10,
                          "label_status": ["ok"] * 7 + ["Infeasible|fallback:prev_plan"] * 3})
    assert check_failure_budget(frame, "dagger_1", 0.01, 5)["failed"] == 0  # the network's own calls
    assert check_failure_budget(frame, "dagger_1", 0.01, 5, "label_status")["failed"] == 3
    with pytest.raises(FailureBudgetExceeded, match="3 of 10 labelling NMPC solves failed"):
        check_failure_budget(frame, "dagger_1", 0.01, 2, "label_status")


def _labelled_runs(statuses_by_run: dict[int, list[str]], t_c: float = 1.0) -> pd.DataFrame:
    frames = [pd.DataFrame({"run": run, "t": np.arange(len(st)) * t_c, "ctrl": True, "status": "ok",
                            "label_status": st}) for run, st in statuses_by_run.items()]
    return pd.concat(frames, ignore_index=True)


def test_labels_of_a_lost_run_near_its_loss_are_outside_the_label_budget():
    """A run the network flew out of the NMPC's state box is lost: its labels from the window before the first
    out-of-box one on are counted apart; a failure earlier in it, or in a run that stayed in the box, counts."""
    from towkite.sim.records import FailureBudgetExceeded, check_label_budget, lost_label_rows

    oob, fail = "Estimate_Out_Of_Bounds|fallback:prev_plan", "Line_Search_Failed|fallback:prev_plan"
    # run 1: fine until t = 20 s, 3 failed labels at t = 20..22, out of the box from t = 23 s on
    lost_run = ["ok"] * 20 + [fail] * 3 + [oob] * 7
    frame = _labelled_runs({0: ["ok"] * 30, 1: lost_run})
    marked = lost_label_rows(frame, 5.0)
    assert marked.sum() == 12 and set(frame.loc[marked, "run"]) == {1}
    assert frame.loc[marked, "t"].min() == 18.0  # 23 s - 5 s
    counts = check_label_budget(frame, "dagger_2", 0.01, 2, 5.0)
    assert counts["failed"] == 0 and counts["calls"] == 48
    assert counts["lost"] == {"runs": 1, "window_s": 5.0, "calls": 12, "failed": 10,
                              "by_status": {oob: 7, fail: 3, "ok": 2}}
    # the window is shorter than the failures' lead: they count, and the budget fails
    with pytest.raises(FailureBudgetExceeded, match="3 of 53 labelling NMPC solves failed"):
        check_label_budget(frame, "dagger_2", 0.01, 2, 0.5)
    # the same failures in a run that never left the box count
    kept = _labelled_runs({0: ["ok"] * 30, 1: ["ok"] * 20 + [fail] * 3 + ["ok"] * 7})
    assert not lost_label_rows(kept, 5.0).any()
    with pytest.raises(FailureBudgetExceeded, match="3 of 60 labelling NMPC solves failed"):
        check_label_budget(kept, "dagger_1", 0.01, 2, 5.0)


def test_labels_attach_to_the_controller_rows_and_a_missing_one_is_an_error():
    from towkite.campaign import _with_labels
    from towkite.sim.control import Label

    frame = pd.DataFrame({"ctrl": [True, False, False, True, False, False], "u": 0.0})
    labels = [Label(1.0, "ok", 0.01), Label(-2.0, "Infeasible|fallback:prev_plan", 0.02)]
    out = _with_labels(frame, labels, "dagger_1", 0)
    assert out["u_label"].tolist()[::3] == [1.0, -2.0] and out["u_label"].isna().sum() == 4
    assert out["label_status"].tolist() == ["ok", "", "", "Infeasible|fallback:prev_plan", "", ""]
    with pytest.raises(RuntimeError, match="1 labels for 2 controller calls"):
        _with_labels(frame, labels[:1], "dagger_1", 0)

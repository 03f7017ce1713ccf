"""The certificate ledger (towkite.verify.ledger) and what the certification takes from it: append-only history,
draw sets compared by seeding key, registered statements, the family-wise confidence and the hash check."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

from conftest import REPO
from ledgers import SHA_A, SHA_B, ledger_text, registration_row, result_row, spent_row
from towkite.sim.draws import draw_set_key
from towkite.verify.certificates import certification, check_fresh_draws, joint_claim
from towkite.verify.ledger import APPENDED_FIELDS, FIELDS, check_append_only, git_versions, parse_ledger, read_ledger

LEDGER = "verification/ledger.csv"
FAMILY = {"name": "family-1", "delta": 0.0025, "budget": 20}
SPEC = {"controller": "nn", "model": "deployed", "source": "host", "t_c": 0.15, "noise_std": 0.01,
        "duration": 0.25, "draw_set": "cert_new", "runs": 1000, "eta": "backoff", "role": "certificate"}
CAMPAIGNS = {"train_eta0": {"draw_set": "train_eta0", "role": "train"},
             "test_rnmpc_eta": {"draw_set": "test", "role": "test"},
             "cert_host": SPEC}
CERTS = {"host": {"campaign": "cert_host", "target": 0.99}}


def _check(ledger, campaigns=CAMPAIGNS, family=FAMILY):
    check_fresh_draws(CERTS, campaigns, ["train_eta0"], ledger, family)


def _with(**changes):
    return {**CAMPAIGNS, "cert_host": {**SPEC, **changes}}


# -------------------------------------------------------------------------------------------- append-only
BASE = ledger_text([spent_row(1, "probe"), spent_row(2, "probe2"), spent_row(3, "guarantee")])


def _lines(text):
    return text.splitlines(keepends=True)


def test_appending_a_row_keeps_the_ledger_append_only():
    longer = BASE + ledger_text([spent_row(4, "test")]).split("\n", 1)[1]
    check_append_only([BASE, longer, longer])


@pytest.mark.parametrize("change", ["dropped", "edited", "reordered", "dropped last"])
def test_the_prefix_check_fails_on_a_changed_history(change):
    lines = _lines(BASE)
    if change == "dropped":
        today = lines[:1] + lines[2:]
    elif change == "edited":
        today = lines[:2] + [lines[2].replace("probe2", "probe3")] + lines[3:]
    elif change == "reordered":
        today = lines[:1] + [lines[2], lines[1]] + lines[3:]
    else:
        today = lines[:-1]
    with pytest.raises(ValueError, match="append-only"):
        check_append_only([BASE, "".join(today)])


def _without_appended_columns(text):
    """A ledger's text as written before the appended columns existed: the header and each row stop before them."""
    keep = len(FIELDS) - len(APPENDED_FIELDS)
    return "".join(",".join(line.rstrip("\n").split(",")[:keep]) + "\n" for line in _lines(text))


def test_a_ledger_written_before_the_claim_column_reads_with_an_empty_claim():
    old = _without_appended_columns(ledger_text([REG, result_row(2, REG, 0)]))
    assert "claim" not in old.splitlines()[0]
    ledger = parse_ledger(old)
    assert [r.claim for r in ledger.rows] == ["", ""] and ledger.rows[0].runs == 1000


def test_appending_a_column_keeps_the_ledger_append_only():
    old = _without_appended_columns(BASE)
    widened = ",".join(FIELDS) + "\n" + old.split("\n", 1)[1]  # the header gains the column, the rows stay
    longer = widened + ledger_text([registration_row(4, "s", "cert_x", claim="floor:1.0")]).split("\n", 1)[1]
    check_append_only([old, widened, longer])
    parse_ledger(longer)
    for header in (",".join([*FIELDS[:-1], "other"]), ",".join(FIELDS[:-2])):
        with pytest.raises(ValueError, match="append-only"):
            check_append_only([old, header + "\n" + old.split("\n", 1)[1]])


@pytest.mark.parametrize("claim, message", [("floor", "not a number"), ("floor:0", "must lie in"),
                                            ("thrust:3", "must lie in"), ("height:1", "is not one of")])
def test_a_registration_with_a_malformed_claim_is_refused(claim, message):
    with pytest.raises(ValueError, match=message):
        parse_ledger(ledger_text([registration_row(1, "s", "cert_x", claim=claim)]))


def test_the_repository_ledger_only_ever_grew():
    """Every committed version of verification/ledger.csv is a prefix of the next and of today's file."""
    if not (REPO / ".git").exists():
        if os.environ.get("CI"):
            pytest.fail("CI must run in a git clone: the ledger's history is checked there")
        pytest.skip("not a git checkout")
    versions = git_versions(LEDGER, REPO)
    assert versions, "verification/ledger.csv has no version"
    check_append_only(versions, LEDGER)
    read_ledger(REPO / LEDGER)


def test_the_repository_ledger_holds_the_history():
    """The earlier regime as recorded: seven flights, host and HIL, at δ = 5 %, and the deployed network's."""
    ledger = read_ledger(REPO / LEDGER)
    regs = ledger.registrations()
    assert [r.family for r in regs].count("legacy-host") == 7 and [r.family for r in regs].count("legacy-hil") == 7
    assert ledger.family_confidence(["legacy-host"]) == pytest.approx(0.65)
    assert ledger.family_confidence(["legacy-host", "legacy-hil"]) == pytest.approx(0.30)
    failed = {r.statement for r in ledger.rows if r.event == "result" and not r.passed}
    assert failed == {"hil@31dc70c", "hil@808327c"}
    assert {r.draw_set for r in ledger.spent()} >= {"guarantee", "test", "validation", "probe", "probe2"}


# ------------------------------------------------------------------------------------------- ledger rows
def test_a_ledger_refuses_a_wrong_key_a_misnumbered_row_and_a_result_out_of_line():
    reg = registration_row(1, "s", "cert_new")
    with pytest.raises(ValueError, match="not the seeding key"):
        parse_ledger(ledger_text([{**reg, "draw_key": 1}]))
    with pytest.raises(ValueError, match="expected 1"):
        parse_ledger(ledger_text([{**reg, "row": 2}]))
    with pytest.raises(ValueError, match="not the Clopper–Pearson bound"):
        parse_ledger(ledger_text([reg, {**result_row(2, reg, 1), "p_sat_lower": "0.999"}]))
    with pytest.raises(ValueError, match="says true"):
        parse_ledger(ledger_text([reg, {**result_row(2, reg, 1), "passed": "false"}]))
    with pytest.raises(ValueError, match="which no earlier row registers"):
        parse_ledger(ledger_text([result_row(1, reg, 0)]))
    with pytest.raises(ValueError, match="a statement flies once"):
        parse_ledger(ledger_text([reg, result_row(2, reg, 0), result_row(3, reg, 0)]))


def test_a_ledger_refuses_two_names_with_one_key():
    assert draw_set_key("cert_host_fresh198__Qyt") == draw_set_key("test")
    with pytest.raises(ValueError, match="share the seeding key"):
        parse_ledger(ledger_text([spent_row(1, "test"), spent_row(2, "cert_host_fresh198__Qyt")]))


# ------------------------------------------------------------------------------- freshness by seeding key
SPENT = parse_ledger(ledger_text([spent_row(1, "cert_old")]))


@pytest.mark.parametrize("name", ["cert_old"])
def test_a_spent_draw_set_is_refused_naming_its_row(name):
    with pytest.raises(ValueError, match="is spent: <ledger> row 1"):
        _check(SPENT, _with(draw_set=name))


def test_a_spent_draw_set_is_refused_also_when_the_campaign_is_renamed():
    campaigns = {k: v for k, v in CAMPAIGNS.items() if k != "cert_host"}
    campaigns["cert_host_renamed"] = {**SPEC, "draw_set": "cert_old"}
    with pytest.raises(ValueError, match="is spent: <ledger> row 1"):
        check_fresh_draws({"host": {"campaign": "cert_host_renamed", "target": 0.99}}, campaigns, [], SPENT, FAMILY)


@pytest.mark.parametrize("colliding, with_", [("cert_host_fresh198__Qyt", "test"),
                                              ("cert_host_fresh529_SBp1", "validation"),
                                              ("cert_host_fresh128_6ZM1", "train_eta"),
                                              ("cert_host_fresh36_0tFi", "cert_host_4")])
def test_a_crc32_colliding_name_is_refused(colliding, with_):
    """Names the hostile pass found: each shares its key with a draw set that flew; both must be refused."""
    assert draw_set_key(colliding) == draw_set_key(with_)
    ledger = parse_ledger(ledger_text([spent_row(1, with_)]))
    with pytest.raises(ValueError, match="same seeding key"):
        _check(ledger, _with(draw_set=colliding))
    # the same collision within the config alone (a campaign on the one, the certificate on the other)
    campaigns = {**_with(draw_set=colliding), "other": {"draw_set": with_, "role": "validation"}}
    with pytest.raises(ValueError, match="same seeding key"):
        _check(parse_ledger(ledger_text([])), campaigns)


REG = registration_row(1, "host@new", "cert_new", runs=1000, duration_s=0.25)
REGISTERED = parse_ledger(ledger_text([REG, result_row(2, REG, 0)]))


def test_the_registered_statement_may_fly_its_draw_set():
    _check(REGISTERED)


@pytest.mark.parametrize("change, value", [("runs", 999), ("duration", 0.2), ("t_c", 0.1), ("source", "hil")])
def test_a_registered_draw_set_refuses_another_statement(change, value):
    """Fewer runs or a shorter duration on the same draws is another statement, refused naming the row."""
    with pytest.raises(ValueError, match="registered in <ledger> row 1 for statement 'host@new'"):
        _check(REGISTERED, _with(**{change: value}))


def test_the_family_budget_is_enforced():
    rows = [registration_row(i + 1, f"s{i}", f"set{i}") for i in range(3)]
    _check(parse_ledger(ledger_text(rows)), family={**FAMILY, "budget": 3})
    with pytest.raises(ValueError, match="over its budget of 2"):
        _check(parse_ledger(ledger_text(rows)), family={**FAMILY, "budget": 2})


# ---------------------------------------------------------------------------- family-wise confidence
def test_the_family_wise_confidence_is_one_minus_the_summed_deltas():
    rows = [registration_row(i + 1, f"s{i}", f"set{i}") for i in range(3)]
    rows += [registration_row(4 + i, f"old{i}", f"old{i}", family="legacy", delta=0.05) for i in range(7)]
    ledger = parse_ledger(ledger_text(rows))
    assert ledger.family_confidence(["family-1"]) == pytest.approx(1 - 3 * 0.0025)
    assert ledger.family_confidence(["legacy"]) == pytest.approx(0.65)
    assert ledger.family_confidence(["legacy", "family-1"]) == pytest.approx(1 - 0.35 - 0.0075)
    full = [registration_row(i + 1, f"s{i}", f"set{i}") for i in range(20)]
    assert parse_ledger(ledger_text(full)).family_confidence(["family-1"]) == pytest.approx(0.95)


# ---------------------------------------------------------------------------------------- the hash check
def _table(n_runs, n_violating, steps=5):
    low = np.where(np.arange(n_runs) < n_violating, 99.0, 104.0)
    rows = [{"run": r, "t": 0.05 * k, "height_m": 120.0 if k else low[r], "eta": 4.0}
            for r in range(n_runs) for k in range(steps)]
    return pd.DataFrame(rows)


def _certify(ledger, network, violating=0, image=None, spec=SPEC):
    sections = certification(
        CERTS, {"cert_host": _table(spec["runs"], violating)},
        {"cert_host": {"eta_used": 4.0, "network_sha256": network}}, {"cert_host": spec}, {"cert_host": 5}, [],
        ["host"], {}, h_min=100.0, t_e=0.05, ledger=ledger, family=FAMILY, images={"cert_host": image})
    return sections["certificates"][0], sections


def test_the_registered_network_reproduces_its_ledger_row():
    cert, sections = _certify(REGISTERED, SHA_A)
    assert cert["registered"] and cert["ledger_row"] == 1 and cert["statement"] == "host@new"
    assert cert["delta"] == 0.0025 and cert["reproduces"] is True and cert["passed"] is True
    assert cert["family_confidence"] == pytest.approx(1 - 0.0025)
    assert sections["joint"]["confidence"] == pytest.approx(1 - 0.0025) and sections["joint"]["passed"]
    # the same network with another result: still that row, reported as differing
    cert, _ = _certify(REGISTERED, SHA_A, violating=3)
    assert cert["registered"] and cert["reproduces"] is False and cert["ledger_result"]["violated"] == 0


def test_another_network_is_an_unregistered_attempt():
    cert, sections = _certify(REGISTERED, SHA_B)
    assert not cert["registered"] and cert["ledger_row"] is None and cert["family_confidence"] is None
    assert cert["delta"] == FAMILY["delta"]  # bounded at the family's δ, but it makes no claim
    assert sections["joint"]["confidence"] is None and sections["joint"]["passed"] is False


def test_a_registered_image_must_match_too():
    reg = registration_row(1, "hil@new", "cert_new", source="hil", image=SHA_B)
    ledger = parse_ledger(ledger_text([reg]))
    spec = {**SPEC, "source": "hil"}
    assert _certify(ledger, SHA_A, image=SHA_B, spec=spec)[0]["registered"]
    assert not _certify(ledger, SHA_A, image=SHA_A, spec=spec)[0]["registered"]


def test_a_joint_claim_needs_registered_members():
    certs = [{"name": "host", "registered": True, "family": "family-1", "passed": True},
             {"name": "hil", "registered": False, "family": None, "passed": True}]
    assert joint_claim(certs, ["host", "hil"], REGISTERED)["confidence"] is None
    with pytest.raises(ValueError, match="not certificates"):
        joint_claim(certs, ["rnmpc"], REGISTERED)


# ------------------------------------------------------------------------------------------------ claims
PAIR = {**SPEC, "controller": "rnmpc", "model": None, "runs": 100, "role": "pairing"}
CLAIMED = {"host": {"campaign": "cert_host", "target": 0.99},
           "floor": {"campaign": "cert_host", "target": 0.999, "claim": "floor:1.0"},
           "thrust": {"campaign": "cert_host", "target": 0.9, "claim": "thrust:0.97", "reference": "pair"}}
CLAIM_ROWS = [REG, registration_row(2, "floor@new", "cert_new", claim="floor:1.0", target=0.999),
              registration_row(3, "thrust@new", "cert_new", claim="thrust:0.97", target=0.9, runs=100)]


def test_statements_of_several_claims_share_their_certificates_runs():
    """The severity and thrust statements fly the satisfaction certificate's runs; the pairing its first draws."""
    check_fresh_draws(CLAIMED, {**CAMPAIGNS, "pair": PAIR}, ["train_eta0"], parse_ledger(ledger_text(CLAIM_ROWS)),
                      FAMILY)


def test_a_pairing_flies_only_for_a_thrust_claim():
    with pytest.raises(ValueError, match=r"draw set 'cert_new' is used by campaign pair \(role pairing\)"):
        check_fresh_draws(CERTS, {**CAMPAIGNS, "pair": PAIR}, ["train_eta0"], REGISTERED, FAMILY)


@pytest.mark.parametrize("change, message", [
    ({"reference": None}, "name its campaign"),
    ({"claim": "floor:1.0"}, "belongs to a thrust claim only"),
    ({"reference": "train_eta0"}, "must be an RNMPC campaign of role pairing"),
])
def test_a_thrust_claim_needs_its_pairing(change, message):
    certs = {**CLAIMED, "thrust": {k: v for k, v in {**CLAIMED["thrust"], **change}.items() if v is not None}}
    campaigns = {**CAMPAIGNS, "pair": PAIR, "train_eta0": {**PAIR, "role": "train", "draw_set": "train_eta0"}}
    with pytest.raises(ValueError, match=message):
        check_fresh_draws(certs, campaigns, ["train_eta0"], parse_ledger(ledger_text(CLAIM_ROWS)), FAMILY)


@pytest.mark.parametrize("change, message", [({"runs": 2000}, "more than the 1000"),
                                             ({"noise_std": 0.03}, "flies noise_std 0.03")])
def test_a_pairing_flies_the_certificates_first_draws_the_same_way(change, message):
    with pytest.raises(ValueError, match=message):
        check_fresh_draws(CLAIMED, {**CAMPAIGNS, "pair": {**PAIR, **change}}, ["train_eta0"],
                          parse_ledger(ledger_text(CLAIM_ROWS)), FAMILY)


def test_a_registration_matches_its_claim_only():
    """A severity certificate is not the satisfaction statement registered on the same draws, nor the reverse."""
    only_satisfaction = parse_ledger(ledger_text([REG]))
    with pytest.raises(ValueError, match="claim floor:1.0"):
        check_fresh_draws({"floor": CLAIMED["floor"]}, CAMPAIGNS, ["train_eta0"], only_satisfaction, FAMILY)


def test_each_claim_counts_its_own_trials():
    """Run 0 dips 1.5 m below h_min, run 1 0.5 m, run 2 stays above; run 2 also makes the least thrust."""
    n = 5
    heights = {0: 98.5, 1: 99.5, 2: 104.0}
    thrust = {0: 300.0, 1: 300.0, 2: 280.0}
    table = pd.DataFrame([{"run": r, "t": 0.05 * k, "height_m": 120.0 if k else heights[r], "eta": 4.0,
                           "thrust_kN": thrust[r], "psi": 0.0} for r in range(3) for k in range(n)])
    reference = pd.DataFrame([{"run": r, "t": 0.05 * k, "thrust_kN": 300.0} for r in range(2) for k in range(n)])
    spec = {**SPEC, "runs": 3}
    campaigns = {"cert_host": spec, "pair": {**PAIR, "runs": 2}}
    certs = {name: entry for name, entry in CLAIMED.items()}
    sections = certification(
        certs, {"cert_host": table, "pair": reference},
        {"cert_host": {"eta_used": 4.0, "network_sha256": SHA_A}}, campaigns, {"cert_host": n, "pair": n}, [],
        ["host"], {}, h_min=100.0, t_e=0.05, ledger=parse_ledger(ledger_text([])), family=FAMILY,
        images={"cert_host": None})
    got = {c["name"]: (c["runs"], c["satisfied"], c["claim"]) for c in sections["certificates"]}
    assert got == {"host": (3, 1, ""), "floor": (3, 2, "floor:1.0"), "thrust": (2, 2, "thrust:0.97")}
    short = reference.assign(thrust_kN=310.0)  # the RNMPC's 310 kN: 300 kN is below 0.97 × 310 = 300.7 kN
    sections = certification(
        {"thrust": certs["thrust"]}, {"cert_host": table, "pair": short},
        {"cert_host": {"eta_used": 4.0, "network_sha256": SHA_A}}, campaigns, {"cert_host": n, "pair": n}, [],
        ["thrust"], {}, h_min=100.0, t_e=0.05, ledger=parse_ledger(ledger_text([])), family=FAMILY,
        images={"cert_host": None})
    assert sections["certificates"][0]["satisfied"] == 0

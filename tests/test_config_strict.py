"""Nothing silently wrong in a config: each attack below passed the checks (or failed late, naming no key) before
the strict loader, and must now be refused while the DAG is built, naming the file or key, the value and the fix.

Most call the DAG-build checks directly (the same functions common.smk calls); one dry run shows the wiring.
"""

from __future__ import annotations

import copy

import pytest
import yaml

from conftest import REPO
from towkite.config_limits import check_limits
from towkite.config_yaml import check_config_files, check_config_overrides, load_config_file, load_strict
from towkite.configuration import ConfigError, check_references, validate_config

SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"
SMOKE_TEXT = (REPO / "config" / "smoke.yaml").read_text()
SMOKE = yaml.safe_load(SMOKE_TEXT)


def smoke(edits: dict) -> dict:
    """A deep copy of the smoke config with ``{"a.b.c": value}`` edits applied."""
    cfg = copy.deepcopy(SMOKE)
    for path, value in edits.items():
        *head, last = path.split(".")
        node = cfg
        for part in head:
            node = node[part]
        node[last] = value
    return cfg


def dag_checks(cfg: dict) -> None:
    """What common.smk runs on a loaded config, in its order."""
    validate_config(cfg, SCHEMA)
    check_references(cfg)
    check_limits(cfg)


def refused(cfg: dict) -> str:
    with pytest.raises(ConfigError) as err:
        dag_checks(cfg)
    return str(err.value)


def line_of(text: str, start: str, after: int = 0) -> int:
    """1-based number of the first line of ``text`` that starts with ``start``, past line ``after``."""
    for number, line in enumerate(text.splitlines(), 1):
        if number > after and line.startswith(start):
            return number
    raise AssertionError(f"no line starts with {start!r}")


def test_the_shipped_configs_pass_every_check():
    check_config_files([REPO / "config" / "smoke.yaml", REPO / "config" / "config.yaml"])
    for name in ("smoke.yaml", "config.yaml"):
        dag_checks(yaml.safe_load((REPO / "config" / name).read_text()))


# ------------------------------------------------------------------------------------------- duplicate keys
def write(tmp_path, text: str):
    path = tmp_path / "mine.yaml"
    path.write_text(text)
    return path


def test_a_doubled_seed_is_refused_with_both_lines(tmp_path):
    path = write(tmp_path, SMOKE_TEXT.replace("seed: 7\n", "seed: 7\nseed: 8\n", 1))
    first = line_of(path.read_text(), "seed:")
    with pytest.raises(ConfigError) as err:
        check_config_files([path])
    assert str(err.value).startswith(f"{path}: key seed is given twice, on line {first} and on line {first + 1};")
    assert "delete one of them" in str(err.value)


def test_a_second_campaign_of_the_same_name_is_refused(tmp_path):
    line = next(ln for ln in SMOKE_TEXT.splitlines() if ln.startswith("  cert_host:"))
    text = SMOKE_TEXT.replace(line, line + "\n" + line.replace("runs: 6", "runs: 1000"), 1)
    path = write(tmp_path, text)
    first = line_of(text, "  cert_host:")
    with pytest.raises(ConfigError, match=f"key campaigns.cert_host is given twice, on line {first} and on line "
                                          f"{first + 1}"):
        check_config_files([path])


def test_a_repeated_key_inside_a_block_mapping_is_refused_with_its_path(tmp_path):
    text = SMOKE_TEXT + "extra:\n  cert:\n    runs: 1000\n    shards: 2\n    runs: 6\n"
    first = line_of(text, "    runs: 1000")
    with pytest.raises(ConfigError, match=f"key extra.cert.runs is given twice, on line {first} and on line "
                                          f"{first + 2}"):
        check_config_files([write(tmp_path, text)])


def test_a_repeated_key_in_a_json_config_is_refused(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text('{"seed": 7,\t"seed": 8}')  # a tab: JSON, not YAML
    with pytest.raises(ConfigError, match="mine.json: key 'seed' is given twice in one JSON object"):
        check_config_files([path])


def test_a_repeated_key_on_one_line_names_the_columns():
    with pytest.raises(ConfigError, match=r"key models\.a\.seed is given twice, on line 2 \(columns 7 and 16\)"):
        load_strict("models:\n  a: {seed: 1, seed: 2}\n", "f.yaml")


def test_a_repeated_key_in_a_config_override_is_refused():
    with pytest.raises(ConfigError, match=r"--config train=\.\.\.: key train\.seed is given twice"):
        check_config_overrides(["seed=1", "train={seed: 1, seed: 2}"])
    with pytest.raises(ConfigError, match=r"key report\.noise\.low is given twice, on line 2 and on line 3"):
        check_config_overrides(["report=noise:\n  low: a\n  low: b\n"])
    check_config_overrides(["report={title: a}", "seed=3", "title=a: b: c"])  # no repeat, or no YAML: passes


def test_the_tools_read_their_config_file_strictly(tmp_path):
    """``python -m towkite.tools.<tool> --config FILE`` reads FILE with the same loader (load_config_file)."""
    assert load_config_file(REPO / "config" / "smoke.yaml") == SMOKE
    with pytest.raises(ConfigError, match="key seed is given twice"):
        load_config_file(write(tmp_path, SMOKE_TEXT.replace("seed: 7\n", "seed: 7\nseed: 8\n", 1)))
    with pytest.raises(ConfigError, match="a config is a mapping of sections"):
        load_config_file(write(tmp_path, "- seed\n"))


def test_a_missing_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="config file .*nope.yaml does not exist"):
        check_config_files([tmp_path / "nope.yaml"])


# ------------------------------------------------------------------------------------------ names, whole
@pytest.mark.parametrize("edits, named", [
    ({"campaigns.cert_host.draw_set": "cert_host_5\n"}, "campaigns.cert_host.draw_set = 'cert_host_5\\n'"),
    ({"verification.sweep_campaign": "eta_sweep\n"}, "verification.sweep_campaign = 'eta_sweep\\n'"),
    ({"firmware.primary_model": "nn_eta_d2\n"}, "firmware.primary_model = 'nn_eta_d2\\n'"),
])
def test_a_name_with_a_trailing_newline_is_refused(edits, named):
    msg = refused(smoke(edits))
    assert named in msg and "as a whole" in msg, msg


def test_a_key_with_a_trailing_newline_is_refused():
    cfg = smoke({})
    cfg["campaigns"]["cert_host_5\n"] = cfg["campaigns"].pop("cert_host")
    assert "campaigns: the key 'cert_host_5\\n' must match" in refused(cfg)


# -------------------------------------------------------------------------------------- integers bounded
@pytest.mark.parametrize("key, value, bound", [
    ("train.seed", 2**64, "<= 9223372036854775807"),
    ("seed", 2**63, "<= 9223372036854775807"),
    ("models.nn_eta0.seed", 2**64, "<= 9223372036854775807"),
    ("verification.random_state", 2**32, "<= 4294967295"),
    ("campaigns.cert_host.runs", 10**6, "<= 100000"),
    ("campaigns.cert_host.shards", 10**5, "<= 10000"),
    ("train.batch_size", 2**40, "<= 2147483647"),
    ("firmware.timing_steps", 10**9, "<= 1000000"),
])
def test_an_integer_beyond_what_its_consumer_takes_is_refused(key, value, bound):
    msg = refused(smoke({key: value}))
    assert f"{key} = {value}:" in msg and f"set {key} {bound}" in msg, msg


def test_a_bound_is_given_with_its_reason():
    msg = refused(smoke({"firmware.stack_reserve": 512}))
    assert ("firmware.stack_reserve = 512: 512 is less than the minimum of 1024; set firmware.stack_reserve >= 1024 "
            "(towkite.embedded.firmware.STACK_RESERVE_MIN: firmware/linker.ld asserts __stack_size >= 1024 [B])") in msg


@pytest.mark.parametrize("key, value, named", [
    ("verification.eta_override", 101.0, "verification.eta_override = 101.0: 101.0 is greater than the maximum of 100"),
    ("campaigns.cert_host.eta", -1.0, "campaigns.cert_host.eta = -1.0: -1.0 is less than the minimum of 0"),
])
def test_a_value_out_of_range_in_one_branch_of_alternatives_names_the_range(key, value, named):
    assert named in refused(smoke({key: value}))


def test_every_integer_of_the_schema_has_a_maximum():
    schema = yaml.safe_load(SCHEMA.read_text())
    unbounded = []

    def walk(node, where):
        if isinstance(node, dict):
            if node.get("type") == "integer" and "maximum" not in node:
                unbounded.append(where)
            for k, v in node.items():
                walk(v, f"{where}/{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{where}/{i}")

    walk(schema, "#")
    assert not unbounded, unbounded


# --------------------------------------------------------------------------------- values that must fit
def test_a_curve_of_too_many_points_is_refused_before_it_is_built():
    msg = refused(smoke({"verification.curve.step": 1e-12}))
    assert ("verification.curve.step = 1e-12 gives 10000000000001 points from eta_min = 0.0 to eta_max = 10.0 m, "
            "more than 1000000; set verification.curve.step >= 1.01e-05 m") in msg
    dag_checks(smoke({"verification.curve.step": 1.01e-05}))  # the suggested step passes


def test_the_curve_grid_refuses_too_many_points_instead_of_a_memory_error():
    from towkite.verify.psat import eta_curve_grid

    with pytest.raises(ValueError, match="verification.curve.step = 1e-12 gives 10000000000001 points"):
        eta_curve_grid(0.0, 10.0, 1e-12)


def test_a_figure_run_beyond_the_campaigns_runs_is_refused():
    msg = refused(smoke({"report.figure_run": 99}))
    assert ("report.figure_run = 99 is not a run of campaign test_rnmpc_eta (report.figure_campaigns.rnmpc), whose "
            "run indices are 0 to 1; set report.figure_run < 2") in msg


def test_an_agreement_run_beyond_the_campaigns_runs_is_refused():
    msg = refused(smoke({"firmware.agreement.runs": [0, 99]}))
    assert ("firmware.agreement.runs[1] = 99 is not a run of campaign nn_eta_tc150 (firmware.agreement.campaign), "
            "whose run indices are 0 to 1; set firmware.agreement.runs[1] < 2") in msg
    assert "runs[0]" not in msg


@pytest.mark.parametrize("key", ["nmpc.t_c", "campaigns.train_eta0.t_c", "campaigns.cert_hil.t_c",
                                 "campaigns.cert_hil.duration"])
def test_a_period_that_is_no_whole_number_of_plant_steps_is_refused(key):
    msg = refused(smoke({key: 0.12 if key.endswith("t_c") else 3.01}))
    assert key in msg and "is not a whole number (>= 1) of plant steps sim.t_e = 0.05 s" in msg, msg
    assert "set a multiple of sim.t_e" in msg


@pytest.mark.parametrize("edits, message", [
    ({"nmpc_solver.fatrop.extra": {"mu_init": 0.1}},
     "nmpc_solver.fatrop.extra.mu_init: set it with nmpc_solver.fatrop.mu_init"),
    ({"draws.E0": [6.0, 4.0]}, "draws.E0 must be [low, high] with low <= high"),
])
def test_settings_a_job_would_refuse_are_refused_at_dag_build(edits, message):
    assert message in refused(smoke(edits))


def test_a_reply_poll_beyond_the_timeout_is_refused():
    msg = refused(smoke({"firmware.reply_poll_s": 0.5, "firmware.timeout_s": 0.25}))
    assert "firmware.reply_poll_s = 0.5 s must be < firmware.timeout_s = 0.25 s" in msg


# ------------------------------------------------------------------------------------------ at DAG build
@pytest.mark.slow
def test_the_dag_build_refuses_each_attack(workflow_copy, run_snakemake):
    """The checks are wired into the DAG build: a dry run fails naming the file or the key."""
    wf = workflow_copy("strict_config")
    (wf / "config" / "dup.yaml").write_text(SMOKE_TEXT.replace("seed: 7\n", "seed: 7\nseed: 8\n", 1))
    proc = run_snakemake(wf, "-n", "--configfile", "config/dup.yaml", check=False)
    assert proc.returncode != 0 and "dup.yaml: key seed is given twice, on line 2 and on line 3" in proc.stdout, \
        proc.stdout[-3000:]

    proc = run_snakemake(wf, "-n", "--configfile", "config/smoke.yaml", "--config", "report={title: a, title: b}",
                         check=False)
    assert proc.returncode != 0 and "--config report=...: key report.title is given twice" in proc.stdout, \
        proc.stdout[-3000:]

    (wf / "config" / "far.yaml").write_text(yaml.safe_dump(smoke({"report.figure_run": 99})))
    proc = run_snakemake(wf, "-n", "--configfile", "config/far.yaml", check=False)
    assert proc.returncode != 0 and "report.figure_run = 99 is not a run of campaign" in proc.stdout, \
        proc.stdout[-3000:]


def test_a_training_campaign_draws_from_its_own_box_inside_the_configs():
    from towkite.campaign import CampaignSpec, _shard_draws

    corner = {"phi0": [0.22, 0.3], "psi0": [-0.45, -0.2]}
    cfg = smoke({"campaigns.train_eta0.box": corner})
    dag_checks(cfg)  # passes
    spec = CampaignSpec.from_config("train_eta0", cfg["campaigns"]["train_eta0"])
    draws = [d for d, _, _ in _shard_draws(cfg, spec, 0, None, None)]
    assert all(0.22 <= d.x0[1] <= 0.3 and -0.45 <= d.x0[2] <= -0.2 for d in draws)
    plain = [d for d, _, _ in _shard_draws(SMOKE, CampaignSpec.from_config("train_eta0",
                                                                          SMOKE["campaigns"]["train_eta0"]), 0, None,
                                           None)]
    assert [d.E0 for d in draws] == [d.E0 for d in plain]  # the same streams: only the initial state's box moved
    assert "box.phi0 = [0.2, 0.4] must be [low, high] with low <= high inside draws.phi0 = [-0.3, 0.3]" in refused(
        smoke({"campaigns.train_eta0.box": {"phi0": [0.2, 0.4]}}))
    assert "only a training campaign (role: train) draws from a box of its own" in refused(
        smoke({"campaigns.val_nn_eta.box": corner}))
    assert "campaigns.train_eta0.box" in refused(smoke({"campaigns.train_eta0.box": {"E0": [4.0, 5.0]}}))

"""The rule files and what reruns after a change: every rule file reads only its own names and common.smk's,
the inputs of rule codegen are the package modules its script imports, and the plans of `snakemake -n` after a
change of the config, the C generator or a campaign table (README.md, "Partial re-runs")."""

from __future__ import annotations

import ast
import builtins
import os
import re
import shutil
import subprocess
import symtable
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest
import snakemake.api  # noqa: F401  (imports snakemake.workflow without tripping over its import circle)
import snakemake.workflow
import yaml
from snakemake.parser import parse
from snakemake.sourcecache import LocalSourceFile, SourceCache

from conftest import REPO
from towkite.scripting import imported_sources

CODEGEN_SCRIPT = Path("workflow") / "scripts" / "firmware_codegen.py"


def _config(root: Path) -> dict:
    """The config the smoke run saw: smoke.yaml, the whole config (never merged over config.yaml)."""
    return yaml.safe_load((root / "config" / "smoke.yaml").read_text())


def _planned(output: str) -> list[tuple[str, dict[str, str]]]:
    """(rule, wildcards) of every job of a dry run's output."""
    return [(rule, wildcards) for rule, wildcards, _inputs in _planned_jobs(output)]


def _planned_jobs(output: str) -> list[tuple[str, dict[str, str], set[str]]]:
    """(rule, wildcards, input files) of every job of a dry run's output."""
    jobs = []
    for block in re.split(r"\n(?=(?:local)?rule \w+:)", output):
        m = re.match(r"(?:local)?rule (\w+):", block.strip())
        if not m:
            continue
        wc = re.search(r"^\s+wildcards: (.*)$", block, re.M)
        wildcards = dict(kv.split("=", 1) for kv in wc.group(1).split(", ")) if wc else {}
        inputs = re.search(r"^\s+input: (.*)$", block, re.M)
        jobs.append((m.group(1), wildcards, set(inputs.group(1).split(", ")) if inputs else set()))
    return jobs


# ------------------------------------------------------------------------------- the names of the rule files
#: What Snakemake gives every rule file besides the builtins.
_SNAKEMAKE_NAMES = set(vars(snakemake.workflow)) | {"config", "workflow", "rules", "checkpoints"}


def _names(snakefile: Path) -> tuple[set[str], set[str]]:
    """(names a rule file defines or imports, global names it reads), from the Python Snakemake compiles it to."""
    with tempfile.TemporaryDirectory() as cache:
        stand_in = SimpleNamespace(sourcecache=SourceCache(cache, runtime_cache_path=cache))
        code = parse(LocalSourceFile(str(snakefile)), stand_in, {})[0]
    top = symtable.symtable(code, str(snakefile), "exec")
    defined = {s.get_name() for s in top.get_symbols() if s.is_assigned() or s.is_imported()}
    read = set()
    tables = [top]
    while tables:
        table = tables.pop()
        tables.extend(table.get_children())
        read |= {s.get_name() for s in table.get_symbols()
                 if s.is_referenced() and (table is top or s.is_global()) and not s.is_imported()}
    return defined, read - set(dir(builtins)) - _SNAKEMAKE_NAMES


def test_rule_files_read_their_own_names_and_common_smk_only():
    """No rule file depends on the order of the includes, except on common.smk (the Snakefile includes it first)."""
    common_defined, common_read = _names(REPO / "workflow" / "rules" / "common.smk")
    assert not common_read - common_defined, f"common.smk reads {sorted(common_read - common_defined)}"
    for snakefile in [REPO / "Snakefile", *sorted((REPO / "workflow" / "rules").glob("*.smk"))]:
        defined, read = _names(snakefile)
        foreign = read - defined - common_defined
        assert not foreign, f"{snakefile.relative_to(REPO)} reads names it takes from neither itself nor common.smk: " \
                            f"{sorted(foreign)}"


def test_no_results_path_is_spelled_outside_common_smk():
    for snakefile in [REPO / "Snakefile", *sorted((REPO / "workflow" / "rules").glob("*.smk"))]:
        if snakefile.name != "common.smk":
            assert "results/" not in re.sub(r"#.*", "", snakefile.read_text()), snakefile


# ------------------------------------------------------------------------------------- the inputs of codegen
def test_imported_sources_follows_the_package_imports(tmp_path):
    src = tmp_path / "src"
    files = {
        "pkg/__init__.py": "",
        "pkg/a.py": "import os\nfrom pkg.b import value\n",
        "pkg/b.py": "from . import c\nvalue = 1\n",  # a module imported by name from its package
        "pkg/c.py": "def later():\n    from .sub import d\n",  # an import inside a function, relative
        "pkg/sub/__init__.py": "",
        "pkg/sub/d.py": "from pkg import a\n",  # back to the start: a circle
        "pkg/unused.py": "",
        "other/__init__.py": "import pkg.unused\n",  # another package: not followed
    }
    for name, text in files.items():
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_text(text)
    script = tmp_path / "script.py"
    script.write_text("import numpy\nimport other\nfrom pkg.a import value\n")
    got = imported_sources(script, src, package="pkg")
    expected = ["pkg/__init__.py", "pkg/a.py", "pkg/b.py", "pkg/c.py", "pkg/sub/__init__.py", "pkg/sub/d.py"]
    assert got == sorted(str(src / name) for name in expected)
    script.write_text("from pkg.missing import value\n")
    with pytest.raises(FileNotFoundError, match="pkg.missing"):
        imported_sources(script, src, package="pkg")


def _loaded_modules(root: Path, script: Path) -> set[str]:
    """The package files Python loads for the import statements of ``script`` (run in ``root``, its src first)."""
    tree = ast.parse(script.read_text())
    imports = ast.unparse(ast.Module([n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))], []))
    listing = ("import os, sys\n"
               "for m in list(sys.modules.values()):\n"
               "    if m.__name__.split('.')[0] == 'towkite':\n"
               "        print(os.path.relpath(m.__file__))\n")
    proc = subprocess.run([sys.executable, "-c", imports + "\n" + listing], cwd=root, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(root / "src")}, check=True)
    return set(proc.stdout.split())


def test_codegen_inputs_are_the_modules_its_script_imports(workflow_copy, run_snakemake, monkeypatch):
    """Every towkite module the codegen script imports, directly or through another, is an input of every
    codegen job: an edit of any regenerates the C. Checked against what Python loads for those imports."""
    root = workflow_copy()
    monkeypatch.chdir(root)
    modules = set(imported_sources(CODEGEN_SCRIPT, "src"))
    assert {"src/towkite/embedded/codegen.py", "src/towkite/model.py", "src/towkite/sim/ekf.py"} <= modules
    loaded = _loaded_modules(root, root / CODEGEN_SCRIPT)
    assert loaded <= modules, f"loaded but not found by imported_sources: {sorted(loaded - modules)}"
    proc = run_snakemake(root, "-n", "--cores", "1", "--configfile", "config/smoke.yaml")
    codegen = [(wildcards, inputs) for rule, wildcards, inputs in _planned_jobs(proc.stdout) if rule == "codegen"]
    assert {w["model"] for w, _ in codegen} == set(_config(root)["firmware"]["models"])
    for wildcards, inputs in codegen:
        assert modules <= inputs, f"codegen ({wildcards['model']}) misses {sorted(modules - inputs)}"


# ----------------------------------------------------------------------------- what reruns after a change
@pytest.mark.slow
def test_changing_train_settings_retrains_without_any_nmpc_solve(smoke_copy, run_snakemake):
    cfg = _config(smoke_copy)
    nothing = run_snakemake(smoke_copy, "-n", "--cores", "2", "--configfile", "config/smoke.yaml")
    assert "Nothing to be done" in nothing.stdout, nothing.stdout[-3000:]
    cfg["train"]["max_epochs"] = int(cfg["train"]["max_epochs"]) + 1
    (smoke_copy / "config" / "smoke_train.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    proc = run_snakemake(smoke_copy, "-n", "--cores", "2", "--configfile", "config/smoke_train.yaml")
    jobs = _planned(proc.stdout)
    rules = {r for r, _ in jobs}
    assert "train" in rules and {"table2", "report"} <= rules, sorted(rules)
    assert {w["model"] for r, w in jobs if r == "train"} == set(cfg["models"])
    simulated = {w["campaign"] for r, w in jobs if r == "simulate"}
    rnmpc = {n for n, c in cfg["campaigns"].items() if c["controller"] == "rnmpc"}
    assert simulated, "network campaigns should re-run with the retrained networks"
    assert not simulated & rnmpc, f"changing train: re-solves NMPC campaigns {sorted(simulated & rnmpc)}"
    assert all(cfg["campaigns"][c]["controller"] in ("nn", "nnq") for c in simulated)
    assert "fit_psat" not in rules  # the sweep is an RNMPC campaign: its η is unchanged


@pytest.mark.slow
@pytest.mark.parametrize("module", ["embedded/codegen.py", "model.py", "sim/ekf.py"])
def test_changing_the_c_generator_rebuilds_the_firmware_without_any_nmpc_solve(smoke_copy, run_snakemake, module):
    """The modules the codegen script imports are inputs of codegen (the generator, and the model and EKF it
    generates the C from): an edit regenerates the C, rebuilds the ELFs and re-runs the HIL columns, and nothing
    upstream of the networks (the other rules do not track the modules their scripts import)."""
    cfg = _config(smoke_copy)
    generator = smoke_copy / "src" / "towkite" / module
    source = generator.read_bytes()
    generator.write_bytes(source + b"# edited\n")  # content: Snakemake skips a newer mtime with the same checksum
    try:
        proc = run_snakemake(smoke_copy, "-n", "--cores", "2", "--configfile", "config/smoke.yaml")
    finally:
        generator.write_bytes(source)
    jobs = _planned(proc.stdout)
    rules = {r for r, _ in jobs}
    assert {"codegen", "firmware", "report"} <= rules, sorted(rules)
    assert {w["model"] for r, w in jobs if r == "codegen"} == set(cfg["firmware"]["models"])
    simulated = {w["campaign"] for r, w in jobs if r == "simulate"}
    firmware = {n for n, c in cfg["campaigns"].items() if c.get("source") in ("hil", "native")}
    assert simulated == firmware, (f"re-simulated {sorted(simulated)}, expected the campaigns that fly the firmware's "
                                   f"C (HIL and native) {sorted(firmware)}")
    assert "train" not in rules and "fit_psat" not in rules


@pytest.mark.slow
def test_changed_sweep_reruns_the_backoff_branch_only(smoke_run, tmp_path_factory, run_snakemake):
    """A new η-sweep table reruns fit_psat and every campaign with ``eta: backoff`` (they take psat.json as an
    input), and leaves the η = 0 campaigns alone. Runs on its own copy so as not to disturb other tests."""
    root = tmp_path_factory.mktemp("sweep_copy") / "repo"
    shutil.copytree(smoke_run, root, symlinks=True)
    cfg = _config(root)
    sweep = root / "results" / "campaigns" / f"{cfg['verification']['sweep_campaign']}.parquet"
    # new content, not only a new mtime: Snakemake (>= 8) does not rerun on a newer input whose checksum is
    # unchanged
    table = pd.read_parquet(sweep)
    table.loc[table.index[0], "height_m"] += 1e-3
    table.to_parquet(sweep, index=False)
    later = sweep.stat().st_mtime + 3600
    os.utime(sweep, (later, later))
    jobs = _planned(run_snakemake(root, "-n", "--cores", "2", "--configfile", "config/smoke.yaml").stdout)
    rules = {r for r, _ in jobs}
    assert "fit_psat" in rules
    simulated = {w["campaign"] for r, w in jobs if r == "simulate"}
    backoff = {n for n, c in cfg["campaigns"].items() if c["eta"] == "backoff"}
    assert backoff <= simulated, sorted(backoff - simulated)
    assert not simulated - backoff, f"not downstream of the sweep, yet planned: {sorted(simulated - backoff)}"


@pytest.mark.slow
def test_changed_nmpc_settings_rerun_every_rnmpc_shard(smoke_run, tmp_path_factory, run_snakemake):
    """The NMPC settings are parameters of the RNMPC shards: a new weight re-solves them all."""
    root = tmp_path_factory.mktemp("nmpc_copy") / "repo"
    shutil.copytree(smoke_run, root, symlinks=True)
    cfg = _config(root)
    cfg["nmpc"]["w_u"] = float(cfg["nmpc"]["w_u"]) * 2
    (root / "config" / "smoke_nmpc.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    jobs = _planned(run_snakemake(root, "-n", "--cores", "2", "--configfile", "config/smoke_nmpc.yaml").stdout)
    planned = {(w["campaign"], int(w["shard"])) for r, w in jobs if r == "simulate"}
    rnmpc = {(n, i) for n, c in cfg["campaigns"].items() if c["controller"] == "rnmpc" for i in range(c["shards"])}
    assert rnmpc <= planned, sorted(rnmpc - planned)


@pytest.mark.slow
def test_changing_train_leaves_the_rnmpc_tables_valid_and_their_jobs_unplanned(smoke_copy, run_snakemake):
    """The tables record what they were flown with (towkite.sim.dependencies), never the ``train:`` section: after
    a change of ``train:`` the RNMPC tables' records still match the config, and the plan reruns none of their
    shards, merges or the backoff fitted on them."""
    from towkite.sim.dependencies import campaign_dependencies, campaign_sections
    from towkite.sim.records import read_record

    cfg = _config(smoke_copy)
    cfg["train"]["batch_size"] = int(cfg["train"]["batch_size"]) + 1
    cfg["train"]["max_epochs"] = int(cfg["train"]["max_epochs"]) + 2
    (smoke_copy / "config" / "smoke_train2.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    jobs = _planned(run_snakemake(smoke_copy, "-n", "--cores", "2", "--configfile", "config/smoke_train2.yaml").stdout)
    rnmpc = {n for n, c in cfg["campaigns"].items() if c["controller"] == "rnmpc"}
    assert rnmpc and "train" in {r for r, _ in jobs}
    replanned = {w["campaign"] for r, w in jobs if r in ("simulate", "merge")} & rnmpc
    assert not replanned, f"a change of train: reruns the RNMPC campaigns {sorted(replanned)}"
    assert "fit_psat" not in {r for r, _ in jobs}
    for name in rnmpc:
        table = smoke_copy / "results" / "campaigns" / f"{name}.parquet"
        depends = campaign_dependencies(cfg["campaigns"][name], campaign_sections(cfg, name))
        assert read_record(table)["depends"] == depends, name  # still the table this config asks for

"""Shared fixtures: the smoke pipeline run once per test session, and helpers to run Snakemake in a copy.

Fixtures
--------
``smoke_run`` (session scope, shared by the pytest-xdist workers)
    A temporary copy of the workflow (``Snakefile``, ``workflow/``, ``config/`` and ``firmware/``, whose
    Makefile and linker script are inputs of the firmware rules, and profiles/) in which
    ``snakemake --cores 2 --configfile config/smoke.yaml`` has run the whole DAG once. Returns the
    :class:`pathlib.Path` of that copy; artifacts are under ``<smoke_run>/results/`` exactly as in a real
    checkout, the Snakemake output is in ``<smoke_run>/smoke.log``. Treat the folder as read-only: every
    test of the session shares it (report tests read the Table II / figures artifacts from it; the pipeline
    tests read the campaign Parquets). A failed pipeline fails every test that uses the fixture, with the
    tail of the log.
``smoke_copy`` (module scope)
    A private copy of the finished ``smoke_run`` (``results/`` and the ``.snakemake/`` metadata, mtimes kept) for
    the tests of one module that run Snakemake in it or change it.
``workflow_copy`` (function scope)
    A factory ``workflow_copy(name) -> Path`` making a fresh copy of the workflow in a new temp folder, for
    tests that need their own (modified) config or their own ``results/``.
``run_snakemake`` (session scope)
    A callable ``run_snakemake(workdir, *args, check=True, timeout=600) -> CompletedProcess`` running the
    venv's ``snakemake`` with ``args`` in ``workdir`` (stdout and stderr merged into ``.stdout``).
``cache`` (module scope)
    An empty compiled-library cache (``TOWKITE_CACHE_DIR``) for the module's tests, so that they compile
    the NMPC libraries themselves and may count compilations.
``model`` (module scope)
    The paper's :class:`towkite.model.KiteModel`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from filelock import FileLock

REPO = Path(__file__).resolve().parents[1]
#: What a working copy of the pipeline needs (firmware/ holds inputs of the firmware rules; verification/ and
#: tests/fixtures/ the paper's and the smoke config's certificate ledgers).
WORKFLOW_ITEMS = ("Snakefile", "workflow", "config", "firmware", "profiles", "src", "verification", "tests/fixtures")
SMOKE_TIMEOUT_S = 1200


def snakemake_executable() -> str:
    """The ``snakemake`` of the interpreter running the tests (the project's venv), else the one on PATH."""
    candidate = Path(sys.executable).parent / "snakemake"
    if candidate.exists():
        return str(candidate)
    found = shutil.which("snakemake")
    if found is None:
        raise RuntimeError("snakemake is not installed next to the test interpreter nor on PATH")
    return found


def copy_workflow(dest: Path) -> Path:
    """Copy the pipeline sources (not ``results/`` nor ``.snakemake/``) into ``dest`` and return it."""
    dest.mkdir(parents=True, exist_ok=True)
    for item in WORKFLOW_ITEMS:
        src = REPO / item
        if not src.exists():
            continue
        if src.is_dir():
            shutil.copytree(src, dest / item,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "build", "*.egg-info"))
        else:
            shutil.copy2(src, dest / item)
    return dest


def snakemake(workdir: Path, *args: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``snakemake *args`` in ``workdir``; with ``check`` a non-zero exit fails the test with the output."""
    proc = subprocess.run(
        [snakemake_executable(), *args], cwd=workdir, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, timeout=timeout,
    )
    if check and proc.returncode != 0:
        pytest.fail(f"snakemake {' '.join(args)} failed in {workdir} (exit {proc.returncode}):\n"
                    f"{proc.stdout[-6000:]}")
    return proc


@pytest.fixture(scope="session")
def run_snakemake():
    """``run_snakemake(workdir, *args, check=True, timeout=600)``: the venv's snakemake in ``workdir``."""
    return snakemake


@pytest.fixture
def workflow_copy(tmp_path_factory):
    """Factory ``workflow_copy(name="wf") -> Path``: a fresh copy of the workflow in a new temp folder."""
    def make(name: str = "wf") -> Path:
        return copy_workflow(tmp_path_factory.mktemp(name))
    return make


#: Fixtures that run the pipeline, Snakemake or a compiler: a test that uses one is marked ``slow``
#: (:func:`pytest_collection_modifyitems`), which ``make check`` leaves out and ``make test`` runs.
SLOW_FIXTURES = frozenset({"smoke_run", "smoke_copy", "workflow_copy", "run_snakemake", "cache"})


def pytest_collection_modifyitems(config, items):
    """Mark ``slow`` every test that uses one of :data:`SLOW_FIXTURES`."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def shared_temp(tmp_path_factory) -> Path:
    """A folder every process of the test session shares: the session's temp folder, which holds each pytest-xdist
    worker's own (``make test`` runs ``-n 2 --dist loadfile``), or the base temp folder without workers."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """Temp copy of the workflow where the whole smoke DAG has run once (see the module docstring): the first worker
    of the session that needs it runs the pipeline, under a file lock, and every worker shares the folder."""
    shared = shared_temp(tmp_path_factory)
    root, outcome = shared / "smoke_run", shared / "smoke_run.exit"
    with FileLock(str(shared / "smoke_run.lock")):
        if not outcome.exists():
            shutil.rmtree(root, ignore_errors=True)  # a worker that died part-way left it
            copy_workflow(root)
            proc = subprocess.run(
                [snakemake_executable(), "--cores", "2", "--configfile", "config/smoke.yaml"],
                cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=SMOKE_TIMEOUT_S,
            )
            (root / "smoke.log").write_text(proc.stdout, encoding="utf-8")
            outcome.write_text(str(proc.returncode))
    if outcome.read_text() != "0":
        pytest.fail(f"smoke pipeline failed in {root} (exit {outcome.read_text()}); tail of the output:\n"
                    f"{(root / 'smoke.log').read_text(encoding='utf-8')[-6000:]}")
    return root


@pytest.fixture(scope="module")
def smoke_copy(smoke_run, tmp_path_factory) -> Path:
    """A private copy of the finished smoke run (results and .snakemake metadata, mtimes kept)."""
    dest = tmp_path_factory.mktemp("smoke_copy") / "repo"
    shutil.copytree(smoke_run, dest, symlinks=True)
    return dest


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("towkite-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("TOWKITE_CACHE_DIR", str(root))
    yield root
    mp.undo()


@pytest.fixture(scope="module")
def model():
    from towkite.model import KiteModel

    return KiteModel()

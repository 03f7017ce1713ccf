"""Provenance of a report: git commit, config hash, package versions, machine — and no times.

Everything here is a function of the checkout, the config and the environment, so a report built twice
from the same inputs on the same machine has the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
from collections.abc import Iterable, Mapping
from importlib import metadata
from typing import Any

#: Packages whose versions the report lists.
PACKAGES = ("towkite", "casadi", "torch", "numpy", "scipy", "pandas", "pyarrow", "scikit-learn", "matplotlib",
            "snakemake", "snakemake-executor-plugin-slurm", "filterpy", "typst", "pypdf", "do-mpc")


def config_hash(config: Mapping[str, Any]) -> str:
    """SHA-256 of the config as canonical JSON (sorted keys, no whitespace)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def git_info(repo_dir: str | os.PathLike = ".") -> dict[str, Any]:
    """``commit`` (HEAD or ``None``), ``dirty`` (uncommitted changes to tracked files) of ``repo_dir``."""
    def run(*args: str) -> str | None:
        try:
            proc = subprocess.run(["git", *args], cwd=repo_dir, capture_output=True, text=True, timeout=20)
        except (OSError, subprocess.SubprocessError):
            return None
        return proc.stdout.strip() if proc.returncode == 0 else None

    commit = run("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None, "note": "not a git checkout (or git unavailable)"}
    status = run("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status) if status is not None else None}


def package_versions(packages: Iterable[str] = PACKAGES) -> dict[str, str]:
    """Installed version of each package, ``"not installed"`` otherwise."""
    out = {}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def machine_info() -> dict[str, Any]:
    """OS, architecture, processor, logical CPUs and Python version."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "system": f"{platform.system()} {platform.release()}",
        "machine": platform.machine(),
        "cpu": cpu or "unknown",
        "logical_cpus": os.cpu_count(),
        "python": sys.version.split()[0],
    }


def collect(config: Mapping[str, Any], repo_dir: str | os.PathLike = ".") -> dict[str, Any]:
    """All provenance: ``git``, ``config_sha256``, ``packages``, ``machine``."""
    return {"git": git_info(repo_dir), "config_sha256": config_hash(config),
            "packages": package_versions(), "machine": machine_info()}

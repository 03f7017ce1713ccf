"""Wall time of the pipeline from Snakemake's ``benchmark:`` files (issue 6, item 3).

Every rule writes ``results/benchmarks/<stage>[/<detail>...].tsv`` (one header line, one line per
repeat; column ``s`` = wall seconds of the job). The *stage* of a file is the first path component under
the benchmarks directory with a ``.tsv`` suffix removed: ``simulate/test_rnmpc_eta0/shard-3.tsv`` →
``simulate``, ``fit_psat.tsv`` → ``fit_psat``; simulate jobs are also grouped per campaign
(``simulate:<campaign>``).

The full run's wall time is inferred from the files themselves: a benchmark file is written when its job
ends, so a job ran over ``[mtime − s, mtime]``; ``wall_s`` spans the earliest start to the latest end.
On a clean run that is the run's wall time without the DAG-building overhead; after partial reruns it spans
every invocation whose jobs are still on disk (``jobs`` says how many records went in).
"""

from __future__ import annotations

import csv
import os
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

BENCH_ROOT = "results/benchmarks"


def read_benchmark(path: str | os.PathLike) -> dict[str, float]:
    """First record of one benchmark TSV: ``s`` (wall seconds), ``cpu_time`` and ``max_rss`` where numeric.

    Raises
    ------
    ValueError
        If the file has no record or no ``s`` column.
    """
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    if not rows or "s" not in rows[0]:
        raise ValueError(f"{path}: not a Snakemake benchmark file (no 's' column or no record)")
    out = {}
    for key in ("s", "cpu_time", "max_rss"):
        try:
            out[key] = float(rows[0].get(key, "nan"))
        except ValueError:
            out[key] = float("nan")
    return out


def stage_of(path: str | os.PathLike, root: str | os.PathLike = BENCH_ROOT) -> tuple[str, str]:
    """``(stage, detail)`` of a benchmark file: first component under ``root`` and the rest, without ``.tsv``."""
    rel = Path(os.path.relpath(path, root))
    if rel.parts[0] == "..":
        raise ValueError(f"{path} is not under {root}")
    parts = list(rel.parts)
    parts[-1] = parts[-1][:-4] if parts[-1].endswith(".tsv") else parts[-1]
    return parts[0], "/".join(parts[1:])


def summarize(paths: Iterable[str | os.PathLike], cores: int | None, root: str | os.PathLike = BENCH_ROOT
              ) -> dict[str, Any]:
    """``pipeline.json``: wall time of the run, cores, seconds per stage and per simulate campaign.

    Parameters
    ----------
    paths : iterable of path-like
        Benchmark TSVs (duplicates are counted once).
    cores : int or None
        Cores Snakemake was given.
    root : path-like
        The benchmarks directory the stages are named relative to.

    Returns
    -------
    dict
        ``wall_s`` (earliest start to latest end, s), ``cores``, ``busy_s`` (sum of all job seconds),
        ``total_s`` (= ``busy_s``), ``jobs``, ``stages`` {stage: {``s``, ``cpu_s``, ``jobs``}},
        ``simulate_campaigns`` {campaign: {``s``, ``jobs``}}, ``parallel_efficiency`` (busy / (wall × cores)).
    """
    unique = sorted({os.path.normpath(p) for p in paths})
    stages: dict[str, dict[str, float]] = defaultdict(lambda: {"s": 0.0, "cpu_s": 0.0, "jobs": 0})
    sim: dict[str, dict[str, float]] = defaultdict(lambda: {"s": 0.0, "jobs": 0})
    starts, ends = [], []
    for p in unique:
        rec = read_benchmark(p)
        stage, detail = stage_of(p, root)
        st = stages[stage]
        st["s"] += rec["s"]
        st["cpu_s"] += rec["cpu_time"] if rec["cpu_time"] == rec["cpu_time"] else 0.0
        st["jobs"] += 1
        if stage == "simulate":
            campaign = detail.split("/", 1)[0]
            sim[campaign]["s"] += rec["s"]
            sim[campaign]["jobs"] += 1
        end = os.stat(p).st_mtime
        ends.append(end)
        starts.append(end - rec["s"])
    busy = sum(v["s"] for v in stages.values())
    wall = (max(ends) - min(starts)) if unique else 0.0
    out: dict[str, Any] = {
        "wall_s": round(wall, 3),
        "cores": int(cores) if cores else None,
        "busy_s": round(busy, 3),
        "total_s": round(busy, 3),
        "jobs": len(unique),
        "parallel_efficiency": round(busy / (wall * cores), 3) if unique and cores and wall > 0 else None,
        "stages": {k: {"s": round(v["s"], 3), "cpu_s": round(v["cpu_s"], 3), "jobs": int(v["jobs"])}
                   for k, v in sorted(stages.items())},
        "simulate_campaigns": {k: {"s": round(v["s"], 3), "jobs": int(v["jobs"])} for k, v in sorted(sim.items())},
        "method": "benchmark files: a job ran over [mtime - s, mtime]; wall_s = latest end - earliest start",
    }
    return out


def discover(root: str | os.PathLike = BENCH_ROOT, exclude_stages: Iterable[str] = ()) -> list[str]:
    """Every ``*.tsv`` under ``root`` except those of ``exclude_stages``, sorted."""
    excl = set(exclude_stages)
    found = []
    for p in sorted(Path(root).rglob("*.tsv")):
        if stage_of(p, root)[0] not in excl:
            found.append(str(p))
    return found

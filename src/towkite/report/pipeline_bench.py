"""Wall time of the pipeline from Snakemake's ``benchmark:`` files.

Every rule writes ``<root>/<rule>[/<detail>...].tsv`` (one header line, one line per repeat; column ``s`` =
wall seconds of the job). The workflow says which rules count and the stage each belongs to (``stages``,
rule → stage), and which rule's files are named ``<campaign>/<shard>`` (``campaign_rule``): its jobs are also
summed per campaign.

The full run's wall time is inferred from the files themselves: a benchmark file is written when its job
ends, so a job ran over ``[mtime − s, mtime]``; ``wall_s`` spans the earliest start to the latest end.
On a clean run that is the run's wall time without the DAG-building overhead; after partial reruns it spans
every invocation whose jobs are still on disk (``jobs`` says how many records went in).
"""

from __future__ import annotations

import csv
import os
from collections import defaultdict
from collections.abc import Collection, Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["discover", "read_benchmark", "rule_of", "summarize"]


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


def rule_of(path: str | os.PathLike, root: str | os.PathLike) -> tuple[str, str]:
    """``(rule, detail)`` of a benchmark file: first component under ``root`` and the rest, without ``.tsv``."""
    rel = Path(os.path.relpath(path, root))
    if rel.parts[0] == "..":
        raise ValueError(f"{path} is not under the benchmarks folder {root}")
    parts = list(rel.parts)
    parts[-1] = parts[-1][:-4] if parts[-1].endswith(".tsv") else parts[-1]
    return parts[0], "/".join(parts[1:])


def summarize(paths: Iterable[str | os.PathLike], cores: int | None, root: str | os.PathLike,
              stages: Mapping[str, str], campaign_rule: str) -> dict[str, Any]:
    """``pipeline.json``: wall time of the run, cores, seconds per stage and per campaign.

    Parameters
    ----------
    paths : iterable of path-like
        Benchmark TSVs (duplicates are counted once).
    cores : int or None
        Cores Snakemake was given.
    root : path-like
        The benchmarks folder the rules are named relative to.
    stages : mapping
        Rule → stage of every rule counted; a file of another rule raises ``ValueError``.
    campaign_rule : str
        The rule whose files are ``<campaign>/<detail>``: its seconds are also summed per campaign.

    Returns
    -------
    dict
        ``wall_s`` (earliest start to latest end, s), ``cores``, ``busy_s`` (sum of all job seconds),
        ``total_s`` (= ``busy_s``), ``jobs``, ``stages`` {stage: {``s``, ``cpu_s``, ``jobs``}},
        ``campaigns`` {campaign: {``s``, ``jobs``}}, ``parallel_efficiency`` (busy / (wall × cores)).
    """
    unique = sorted({os.path.normpath(p) for p in paths})
    per_stage: dict[str, dict[str, float]] = defaultdict(lambda: {"s": 0.0, "cpu_s": 0.0, "jobs": 0})
    per_campaign: dict[str, dict[str, float]] = defaultdict(lambda: {"s": 0.0, "jobs": 0})
    starts, ends = [], []
    for p in unique:
        rec = read_benchmark(p)
        rule, detail = rule_of(p, root)
        if rule not in stages:
            raise ValueError(f"{p}: rule {rule!r} has no stage; stages are given for {sorted(stages)}")
        st = per_stage[stages[rule]]
        st["s"] += rec["s"]
        st["cpu_s"] += rec["cpu_time"] if rec["cpu_time"] == rec["cpu_time"] else 0.0
        st["jobs"] += 1
        if rule == campaign_rule:
            campaign = detail.split("/", 1)[0]
            per_campaign[campaign]["s"] += rec["s"]
            per_campaign[campaign]["jobs"] += 1
        end = os.stat(p).st_mtime
        ends.append(end)
        starts.append(end - rec["s"])
    busy = sum(v["s"] for v in per_stage.values())
    wall = (max(ends) - min(starts)) if unique else 0.0
    return {
        "wall_s": round(wall, 3),
        "cores": int(cores) if cores else None,
        "busy_s": round(busy, 3),
        "total_s": round(busy, 3),
        "jobs": len(unique),
        "parallel_efficiency": round(busy / (wall * cores), 3) if unique and cores and wall > 0 else None,
        "stages": {k: {"s": round(v["s"], 3), "cpu_s": round(v["cpu_s"], 3), "jobs": int(v["jobs"])}
                   for k, v in sorted(per_stage.items())},
        "campaign_rule": campaign_rule,
        "campaigns": {k: {"s": round(v["s"], 3), "jobs": int(v["jobs"])} for k, v in sorted(per_campaign.items())},
        "method": "benchmark files: a job ran over [mtime - s, mtime]; wall_s = latest end - earliest start",
    }


def discover(root: str | os.PathLike, rules: Collection[str]) -> list[str]:
    """Every ``*.tsv`` under ``root`` of one of ``rules``, sorted (files of other or former rules are left out)."""
    return [str(p) for p in sorted(Path(root).rglob("*.tsv")) if rule_of(p, root)[0] in rules]

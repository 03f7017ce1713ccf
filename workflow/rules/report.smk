# The report stage: Table II, the figures, per-stage wall time, report.json and the PDF.
# Included by the Snakefile after common.smk, which provides `config`, `ALL_TARGETS`, the paths, the report
# settings (REPORT) and the input functions of these rules. The report's inputs (the names are listed in
# towkite.report.data) come from the config and the rules only: an optional artifact of another stage is an input
# when a rule of this workflow makes it or `report.require` lists it -- never because the file happens to exist (the
# bench files come from `make bench`; the report says so when they are not inputs).

from towkite.provenance import config_hash
from towkite.report.table2 import table2_entries

#: Rules whose benchmark files pipeline.json does not count: the report runs after it.
_UNTIMED_RULES = ("report",)
#: The rule whose benchmark files are <campaign>/<shard>: pipeline.json also sums it per campaign.
_CAMPAIGN_RULE = "simulate"

_TABLE2_ENTRIES = [
    # with the section hashes each table must record (towkite.sim.dependencies)
    {**entry, "depends": campaign_depends(entry["campaign"])}
    for entry in table2_entries(
        config["campaigns"], config["sim"]["t_e"], campaign_table, lambda model: model_file(model, "weights.json")
    )
]


# quick jobs that read what the others made: on a cluster they run on the submit host
localrules:
    figures,
    pipeline_bench,
    report,
    table2,


#: Figures copied byte for byte: output name -> input name of rule `figures`.
_FIGURE_COPIES = {
    name: {"fig_eta_sweep": "psat_png", "fig_dips": "dips_png"}.get(name, f"loss_{name.removeprefix('fig_loss_')}")
    for name in FIGURE_OUTPUTS
    if name in ("fig_eta_sweep", "fig_dips") or name.startswith("fig_loss_")
}


_OWN_TARGETS = [PIPELINE_BENCH, REPORT_PDF, REPORT_TYP, REPORT_JSON]


rule table2:
    """Table II metrics per test campaign, long form with the paper's values."""
    input:
        campaigns=[e["parquet"] for e in _TABLE2_ENTRIES],
        weights=sorted({e["weights"] for e in _TABLE2_ENTRIES if e["weights"]}),
        # the verified backoff, which every eta: backoff table must have flown
        psat=[PSAT_JSON] if any(e["spec"]["eta"] == "backoff" for e in _TABLE2_ENTRIES) else [],
    output:
        csv=TABLE2_CSV,
        md=TABLE2_MD,
    log:
        log_file("table2"),
    benchmark:
        benchmark_file("table2")
    params:
        entries=_TABLE2_ENTRIES,
        h_min=config["kite"]["h_min"],
    script:
        "../scripts/table2.py"


rule figures:
    """Fig. 2, Fig. 3, the η-sweep and the training curves as PNGs in one folder."""
    input:
        **figure_inputs(),
    output:
        **{k: report(v, category="Figures", caption="../report/figure.rst") for k, v in FIGURE_OUTPUTS.items()},
    log:
        log_file("figures"),
    benchmark:
        benchmark_file("figures")
    params:
        tables=report_tables(),
        campaigns=FIGURE_CAMPAIGNS,
        run=REPORT["figure_run"],
        copies=_FIGURE_COPIES,
        h_min=config["kite"]["h_min"],
    script:
        "../scripts/figures.py"


if "fig_trajectory" in FIGURE_OUTPUTS:

    rule animation:
        """One run of Fig. 2's campaigns as an animated GIF, the RNMPC and the network side by side."""
        input:
            camp_rnmpc=campaign_table(FIGURE_CAMPAIGNS["rnmpc"]),
            camp_nn=campaign_table(FIGURE_CAMPAIGNS["nn"]),
        output:
            gif=report(KITE_GIF, category="Figures", caption="../report/kite.rst"),
        log:
            log_file("animation"),
        benchmark:
            benchmark_file("animation")
        params:
            tables={k: v for k, v in report_tables().items() if k in ("camp_rnmpc", "camp_nn")},
            campaigns=FIGURE_CAMPAIGNS,
            run=REPORT["figure_run"],
            h_min=config["kite"]["h_min"],
        script:
            "../scripts/animation.py"

    ALL_TARGETS.append(KITE_GIF)


rule pipeline_bench:
    """Seconds per stage from the benchmark TSVs, wall time of the run and cores -> pipeline.json."""
    input:
        # every final target of the other stages, so every benchmark file of the DAG exists before this job
        lambda wc: sorted({t for t in ALL_TARGETS if t not in _OWN_TARGETS}),
    output:
        json=report(PIPELINE_BENCH, category="Speed", caption="../report/pipeline.rst"),
    log:
        log_file("pipeline_bench"),
    # threads = the run's cores: the job reads them as snakemake.threads (threads, unlike params, do not
    # trigger a rerun, so a later `--cores 1` invocation does not redo this summary of the earlier run)
    threads: lambda wc: int(workflow._cores or 1)
    params:
        root=BENCHMARKS,
        # rule -> stage: every rule with a benchmark file (evaluated once all rule files are parsed)
        stages=lambda wc: {
            r.name: r.name for r in workflow.rules if r.benchmark is not None and r.name not in _UNTIMED_RULES
        },
        campaign_rule=_CAMPAIGN_RULE,
    script:
        "../scripts/pipeline_bench.py"


rule report:
    """report.json from the artifacts, laid out by the package's typst template into the PDF."""
    input:
        unpack(report_inputs),
    output:
        json=REPORT_JSON,
        typ=REPORT_TYP,
        pdf=report(REPORT_PDF, category="Report", caption="../report/report.rst"),
    log:
        log_file("report"),
    benchmark:
        benchmark_file("report")
    params:
        tables=report_tables(),
        settings={k: v for k, v in REPORT.items() if k != "require"},
        context=report_context,
        producers=report_producers,
        config_sha256=config_hash(config),
    script:
        "../scripts/report.py"


ALL_TARGETS.extend([TABLE2_CSV, TABLE2_MD])
ALL_TARGETS.extend(FIGURE_OUTPUTS.values())
ALL_TARGETS.extend(_OWN_TARGETS)

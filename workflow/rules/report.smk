# Stage 10 (DESIGN §2; issue 6): figures, per-stage wall time, the PDF report.
# Included by the Snakefile after the other rule files; common.smk provides `config`, `CAMPAIGNS`, `ALL_TARGETS`.
# Inputs are listed from the config and the rules only (towkite.report.document.report_inputs); an optional artifact of
# another stage (results/bench/nmpc.json, results/bench/nn.json, results/hil/agreement.json) is an input when a
# rule of this workflow makes it or when `report.require` lists it -- never because the file happens to exist
# (the bench files come from `make bench`; the report says so when they are not inputs).


from towkite.report.document import figure_inputs, figure_outputs, report_inputs, report_settings
from towkite.report.table2 import table2_entries
from towkite.provenance import config_hash

#: Rules whose benchmark files pipeline.json does not count: the report runs after it.
_UNTIMED_RULES = ("report",)
#: The rule whose benchmark files are <campaign>/<shard>: pipeline.json also sums it per campaign.
_CAMPAIGN_RULE = "simulate"

_REPORT = report_settings(config)
_TABLE2_ENTRIES = table2_entries(config["campaigns"], config["sim"]["t_e"], campaign_table,
                                 lambda model: model_file(model, "weights.json"))
localrules: figures, pipeline_bench, report

_OWN_TARGETS = ["results/bench/pipeline.json", "results/report/report.pdf", "results/report/report.typ"]


rule table2:
    """Table II metrics per test campaign, long form with the paper's values."""
    input:
        campaigns=[e["parquet"] for e in _TABLE2_ENTRIES],
        weights=sorted({e["weights"] for e in _TABLE2_ENTRIES if e["weights"]}),
    output:
        csv=TABLE2_CSV,
        md=TABLE2_MD,
    params:
        entries=_TABLE2_ENTRIES,
        h_min=config["kite"]["h_min"],
    log:
        log_file("table2"),
    benchmark:
        benchmark_file("table2")
    script:
        "../scripts/table2.py"


rule figures:
    """Fig. 2, Fig. 3, the η-sweep and the training curves as PNGs under results/figures/."""
    input:
        **figure_inputs(config),
    output:
        **{k: report(v, category="Figures", caption="../report/figure.rst") for k, v in figure_outputs(config).items()},
    params:
        settings={k: _REPORT[k] for k in ("figure_campaigns", "figure_run")},
        h_min=config["kite"]["h_min"],
    log:
        "results/logs/figures.log",
    benchmark:
        "results/benchmarks/figures.tsv"
    script:
        "../scripts/figures.py"


rule pipeline_bench:
    """Seconds per stage from the benchmark TSVs, wall time of the run and cores -> results/bench/pipeline.json."""
    input:
        # every final target of the other stages, so every benchmark file of the DAG exists before this job
        lambda wc: sorted({t for t in ALL_TARGETS if t not in _OWN_TARGETS}),
    output:
        json=report(PIPELINE_BENCH, category="Speed", caption="../report/pipeline.rst"),
    params:
        root=BENCHMARKS,
        # rule -> stage: every rule with a benchmark file (evaluated once all rule files are parsed)
        stages=lambda wc: {r.name: r.name for r in workflow.rules
                           if r.benchmark is not None and r.name not in _UNTIMED_RULES},
        campaign_rule=_CAMPAIGN_RULE,
    log:
        log_file("pipeline_bench"),
    # threads = the run's cores: the job reads them as snakemake.threads (threads, unlike params, do not
    # trigger a rerun, so a later `--cores 1` invocation does not redo this summary of the earlier run)
    threads: lambda wc: int(workflow._cores or 1)
    script:
        "../scripts/pipeline_bench.py"


rule report:
    """The typst report: Table II beside the paper's, the figures, backoff, embedded, speed, provenance."""
    input:
        # evaluated when the DAG is built, after every rule file is parsed: an optional artifact is an input
        # when any rule makes it or report.require lists it (see towkite.report.document.report_inputs)
        unpack(lambda wc: report_inputs(config, producible=lambda p: any(
            r.is_producer(p) for r in workflow.rules if r.name not in ("all", "report")))),
    output:
        pdf=report("results/report/report.pdf", category="Report", caption="../report/report.rst"),
        typ="results/report/report.typ",
    params:
        config_sha256=config_hash(config),
    log:
        "results/logs/report.log",
    benchmark:
        "results/benchmarks/report.tsv"
    script:
        "../scripts/report.py"


ALL_TARGETS.extend([TABLE2_CSV, TABLE2_MD])
ALL_TARGETS.extend(figure_outputs(config).values())
ALL_TARGETS.extend(_OWN_TARGETS)

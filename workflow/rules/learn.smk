# Deep-learning approximation of the robust NMPC: rule `train`.
# Included by the Snakefile, which provides the validated `config` and the list `ALL_TARGETS`.
# The config helpers live in the package (towkite.policy.dataset, towkite.report.table2), where they are tested.

from towkite.policy.dataset import training_campaign, training_settings
from towkite.report.table2 import table2_entries

_TABLE2_ENTRIES = table2_entries(config)


wildcard_constraints:
    model=r"[A-Za-z0-9_\-]+",


rule train:
    """Torch MLP (L x M tanh) on the controller rows of a campaign; early stopping on a split by run."""
    input:
        campaign=lambda wc: campaign_table(training_campaign(config, wc.model)),
    output:
        model=model_file("{model}", "model.pt"),
        weights=model_file("{model}", "weights.json"),
        metrics=model_file("{model}", "metrics.json"),
        loss=report(model_file("{model}", "loss.png"), category="Training", subcategory="{model}"),
    params:
        train=lambda wc: training_settings(config, wc.model),
        campaign=lambda wc: training_campaign(config, wc.model),
        spec=lambda wc: config["campaigns"][training_campaign(config, wc.model)],
        u_max=config["kite"]["u_max"],
    log:
        log_file("train", "{model}"),
    benchmark:
        benchmark_file("train", "{model}")
    threads: 1
    script:
        "../scripts/train.py"


rule table2:
    """Table II metrics per campaign, long form with the paper's values (DESIGN §1 "Table II rows")."""
    input:
        campaigns=[e["parquet"] for e in _TABLE2_ENTRIES],
        weights=sorted({e["weights"] for e in _TABLE2_ENTRIES if e["weights"]}),
    output:
        csv="results/tables/table2.csv",
        md="results/tables/table2.md",
    params:
        entries=_TABLE2_ENTRIES,
        h_min=config["kite"]["h_min"],
    log:
        "results/logs/table2.log",
    benchmark:
        "results/benchmarks/table2.tsv"
    script:
        "../scripts/table2.py"


ALL_TARGETS.extend(expand("results/models/{model}/weights.json", model=config.get("models") or {}))
ALL_TARGETS.extend(["results/tables/table2.csv", "results/tables/table2.md"])

# Deep-learning approximation of the robust NMPC (DESIGN §2 stages 3–4): rule `train` (`table2` is in report.smk).
# Included by the Snakefile, which provides the validated `config` and the list `ALL_TARGETS`.
# The config helpers live in the package (towkite.policy.dataset), where they are tested.

from towkite.policy.dataset import training_campaign_path, training_settings


wildcard_constraints:
    model=r"[A-Za-z0-9_\-]+",


rule train:
    """Torch MLP (L x M tanh) on the controller rows of a campaign; early stopping on a split by run."""
    input:
        campaign=lambda wc: training_campaign_path(config, wc.model),
    output:
        model="results/models/{model}/model.pt",
        weights="results/models/{model}/weights.json",
        metrics="results/models/{model}/metrics.json",
        loss=report("results/models/{model}/loss.png", category="Training", subcategory="{model}"),
    params:
        train=lambda wc: training_settings(config, wc.model),
        u_max=config["kite"]["u_max"],
    log:
        "results/logs/train/{model}.log",
    benchmark:
        "results/benchmarks/train/{model}.tsv"
    threads: 1
    script:
        "../scripts/train.py"


ALL_TARGETS.extend(expand("results/models/{model}/weights.json", model=config.get("models") or {}))

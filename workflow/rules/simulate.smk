# Stages 1-2 (DESIGN §2): closed-loop shards of a campaign, merged into one table.

from towkite.campaign import BACKOFF

PSAT_FILE = "results/verification/psat.json"


wildcard_constraints:
    campaign=r"[A-Za-z0-9_\-]+",
    shard=r"\d+",


def _simulate_inputs(wildcards):
    spec = CAMPAIGNS[wildcards.campaign]
    inputs = {}
    if spec.source == "hil":
        image = "firmware_q.elf" if spec.controller == "nnq" else "firmware.elf"
        inputs["elf"] = f"results/firmware/{spec.model}/{image}"
    elif spec.controller == "nn":
        inputs["weights"] = f"results/models/{spec.model}/weights.json"
    if spec.eta == BACKOFF:
        inputs["psat"] = PSAT_FILE
    return inputs


rule simulate:
    """Closed-loop runs of one shard: plant + noise + EKF + controller (DESIGN §3 rows)."""
    input:
        unpack(_simulate_inputs),
    output:
        "results/campaigns/{campaign}/shard-{shard}.parquet",
    params:
        spec=lambda wc: config["campaigns"][wc.campaign],
    log:
        "results/logs/simulate/{campaign}/shard-{shard}.log",
    benchmark:
        "results/benchmarks/simulate/{campaign}/shard-{shard}.tsv"
    threads: 1
    script:
        "../scripts/simulate.py"


rule merge:
    """Shards -> one campaign table, ordered by run and time."""
    input:
        lambda wc: expand(
            "results/campaigns/{campaign}/shard-{shard}.parquet",
            campaign=wc.campaign, shard=range(CAMPAIGNS[wc.campaign].shards),
        ),
    output:
        report("results/campaigns/{campaign}.parquet", category="Campaigns"),
    log:
        "results/logs/merge/{campaign}.log",
    benchmark:
        "results/benchmarks/merge/{campaign}.tsv"
    script:
        "../scripts/merge.py"


ALL_TARGETS.extend(expand("results/campaigns/{campaign}.parquet", campaign=CAMPAIGNS))

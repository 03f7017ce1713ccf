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


def _simulate_params(wildcards):
    """Every config value a shard depends on, so that changing one reruns exactly the affected shards.

    The NMPC settings matter to RNMPC campaigns only: retuning the network leaves them alone, and changing
    the NMPC leaves the network campaigns alone (their dependence on it goes through the trained weights).
    """
    spec = CAMPAIGNS[wildcards.campaign]
    shared = {key: config[key] for key in ("seed", "kite", "sim", "ekf", "draws")}
    if spec.controller == "rnmpc":
        shared["nmpc"] = config["nmpc"]
    if spec.source == "hil":
        shared["firmware"] = {k: v for k, v in config["firmware"].items()
                              if k in ("icount_shift", "timeout_s", "clock_mhz", "cpi_assumed")}
    return {"spec": config["campaigns"][wildcards.campaign], "shared": shared}


rule simulate:
    """Closed-loop runs of one shard: plant + noise + EKF + controller (DESIGN §3 rows)."""
    input:
        unpack(_simulate_inputs),
    output:
        "results/campaigns/{campaign}/shard-{shard}.parquet",
    params:
        settings=_simulate_params,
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

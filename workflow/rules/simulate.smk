# Closed-loop campaigns: the runs of one shard (rule simulate), merged into one table per campaign (rule merge).
# Included after common.smk, which provides the validated `config`, CAMPAIGNS, the path helpers and ALL_TARGETS.

from towkite.campaign import BACKOFF


wildcard_constraints:
    campaign=r"[A-Za-z0-9_\-]+",
    shard=r"\d+",


def simulate_inputs(wildcards):
    """The artifacts a shard reads: the firmware image (HIL), the network (host nn), psat.json (eta: backoff)."""
    spec = CAMPAIGNS[wildcards.campaign]
    inputs = {}
    if spec.source == "hil":
        image = "firmware_q.elf" if spec.controller == "nnq" else "firmware.elf"
        inputs["elf"] = firmware_file(spec.model, image)
    elif spec.controller == "nn":
        inputs["weights"] = model_file(spec.model, "weights.json")
    if spec.eta == BACKOFF:
        inputs["psat"] = PSAT_JSON
    return inputs


def simulate_params(wildcards):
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
                              if k in ("icount_shift", "timeout_s", "clock_mhz", "cpi_assumed", "reply_poll_s")}
    return {"spec": config["campaigns"][wildcards.campaign], "shared": shared}


rule simulate:
    """Closed-loop runs of one shard: plant + noise + EKF + controller (rows of the data contract)."""
    input:
        unpack(simulate_inputs),
    output:
        campaign_shard("{campaign}", "{shard}"),
    params:
        settings=simulate_params,
    log:
        log_file("simulate", "{campaign}", "shard-{shard}"),
    benchmark:
        benchmark_file("simulate", "{campaign}", "shard-{shard}")
    threads: 1
    script:
        "../scripts/simulate.py"


rule merge:
    """Shards -> one campaign table, ordered by run and time."""
    input:
        lambda wc: [campaign_shard(wc.campaign, s) for s in range(CAMPAIGNS[wc.campaign].shards)],
    output:
        report(campaign_table("{campaign}"), category="Campaigns"),
    log:
        log_file("merge", "{campaign}"),
    benchmark:
        benchmark_file("merge", "{campaign}")
    script:
        "../scripts/merge.py"


ALL_TARGETS.extend(campaign_table(c) for c in CAMPAIGNS)

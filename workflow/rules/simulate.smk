# Closed-loop campaigns: the runs of one shard (rule simulate), merged into one table per campaign (rule merge).
# Included after common.smk, which provides the validated `config`, CAMPAIGNS, the path helpers and ALL_TARGETS.


wildcard_constraints:
    campaign=r"[A-Za-z0-9_\-]+",
    shard=r"\d+",


# merge only concatenates shards: on a cluster it runs on the submit host, not as a job of its own
localrules:
    merge,


rule simulate:
    """Closed-loop runs of one shard: plant + noise + EKF + controller (rows of the data contract)."""
    input:
        unpack(simulate_inputs),
    output:
        campaign_shard("{campaign}", "{shard}"),
    log:
        log_file("simulate", "{campaign}", "shard-{shard}"),
    benchmark:
        benchmark_file("simulate", "{campaign}", "shard-{shard}")
    threads: 1
    params:
        settings=simulate_params,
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
    params:
        spec=lambda wc: config["campaigns"][wc.campaign],
        # the section hashes every shard must record (towkite.sim.dependencies)
        depends=lambda wc: campaign_depends(wc.campaign),
        failure_budget=config["failure_budget"],
    script:
        "../scripts/merge.py"


ALL_TARGETS.extend(campaign_table(c) for c in CAMPAIGNS)

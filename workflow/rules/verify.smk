# The backoff η from the η-sweep (rule fit_psat) and the confidence bounds for deployed controllers (rule
# guarantee). Included after common.smk, which provides the validated `config`, the path helpers and ALL_TARGETS.
# Nothing here reads results while the DAG is built: η is read inside the jobs that need it
# (towkite.verify.backoff.read_backoff), so a dry run from clean plans everything.


rule fit_psat:
    input:
        campaign=campaign_table(VERIFICATION.sweep_campaign),
        # the certified rule's RNMPC runs
        dips=[campaign_table(c) for c in DIP_CAMPAIGNS],
    output:
        json=PSAT_JSON,
        png=report(PSAT_PNG, category="Verification", subcategory="backoff"),
    log:
        log_file("fit_psat"),
    benchmark:
        benchmark_file("fit_psat")
    params:
        # only the keys fit_psat uses, so editing the guarantee's own settings does not rerun it (confidence and the
        # certified rule's keys are among them: psat.json states the rule's confidence and tail check)
        settings=VERIFICATION.psat_params(),
        campaign=VERIFICATION.sweep_campaign,
        spec=config["campaigns"][VERIFICATION.sweep_campaign],
        h_min=config["kite"]["h_min"],
        t_e=config["sim"]["t_e"],
        # steps per run of the sweep (duration / t_e): a truncated run is an error naming it
        n_steps=steps_per_run(VERIFICATION.sweep_campaign),
        dip_campaigns=list(DIP_CAMPAIGNS),
        dip_specs={c: config["campaigns"][c] for c in DIP_CAMPAIGNS},
        # the section hashes each table must record (towkite.sim.dependencies)
        depends={c: campaign_depends(c) for c in sorted({VERIFICATION.sweep_campaign, *DIP_CAMPAIGNS})},
        dip_steps={c: steps_per_run(c) for c in DIP_CAMPAIGNS},
    script:
        "../scripts/fit_psat.py"


rule equality_proof:
    """A native campaign's first runs flown again by its network's semihosting and UART images under QEMU: the same
    rows, or the job fails naming the first differing step."""
    input:
        unpack(equality_inputs),
    output:
        equality_proof_file("{campaign}"),
    log:
        log_file("equality_proof", "{campaign}"),
    benchmark:
        benchmark_file("equality_proof", "{campaign}")
    params:
        # the spec and the sections its shards were flown with, and the emulator's settings
        settings=simulate_params,
        depends=lambda wc: campaign_depends(wc.campaign),
        hil=HIL_SETTINGS,
        counts=lambda wc: equality_counts(wc.campaign),
    script:
        "../scripts/equality_proof.py"


rule guarantee:
    input:
        campaigns=[campaign_table(c) for c in VERIFICATION.guarantee_campaigns],
        # the native validations and certificates stand on equality proofs (EVALUATED_PROOFS), which it checks
        equality=[equality_proof_file(p) for p in dict.fromkeys(EVALUATED_PROOFS.values())],
        certificates=[campaign_table(c) for c in CERTIFICATE_CAMPAIGNS],
        # the robust NMPC on a certificate's first draws, which its thrust claim compares with
        pairings=[campaign_table(c) for c in PAIRING_CAMPAIGNS],
        validation=[campaign_table(c) for c in VALIDATION_CAMPAIGNS],
        psat=PSAT_JSON,
        # the networks the certificates flew: each table must record their hash; and their weights.json, whose hash
        # the certificate states (a firmware image's bytes depend on the checkout's path through its debug info)
        networks=sorted({network_of(c) for c in CERTIFICATE_CAMPAIGNS} - {None}),
        weights=sorted({weights_of(c) for c in CERTIFICATE_CAMPAIGNS} - {None}),
        # the registered statements each certificate is compared with
        ledger=VERIFICATION.ledger,
    output:
        json=GUARANTEE_JSON,
        png=report(DIPS_PNG, category="Verification", subcategory="certificates"),
    log:
        log_file("guarantee"),
    benchmark:
        benchmark_file("guarantee")
    params:
        names=list(VERIFICATION.guarantee_campaigns),
        specs={c: config["campaigns"][c] for c in VERIFICATION.guarantee_campaigns},
        expected_runs={c: config["campaigns"][c]["runs"] for c in VERIFICATION.guarantee_campaigns},
        # steps per run = duration / t_e from the config: γ_h is over the whole run, whose length must not
        # be inferred from the (possibly truncated) rows
        expected_steps={c: steps_per_run(c) for c in VERIFICATION.guarantee_campaigns},
        confidence=VERIFICATION.confidence,
        family=dict(VERIFICATION.family),
        figure_eight=VERIFICATION.figure_eight.as_config(),
        pairs=list(VERIFICATION.runs_needed),
        h_min=config["kite"]["h_min"],
        t_e=config["sim"]["t_e"],
        certificates={k: dict(v) for k, v in VERIFICATION.certificates.items()},
        joint=list(VERIFICATION.joint_certificates),
        validation=list(VALIDATION_CAMPAIGNS),
        certificate_campaigns=list(CERTIFICATE_CAMPAIGNS),
        pairings=list(PAIRING_CAMPAIGNS),
        proven_by=EVALUATED_PROOFS,
        networks={c: network_of(c) for c in CERTIFICATE_CAMPAIGNS},
        weights={c: weights_of(c) for c in CERTIFICATE_CAMPAIGNS},
        # the section hashes each table must record (towkite.sim.dependencies)
        depends={
            c: campaign_depends(c)
            for c in sorted(
                {
                    *VERIFICATION.guarantee_campaigns,
                    *VALIDATION_CAMPAIGNS,
                    *CERTIFICATE_CAMPAIGNS,
                    *PAIRING_CAMPAIGNS,
                }
            )
        },
        all_specs={
            c: config["campaigns"][c]
            for c in sorted({*VALIDATION_CAMPAIGNS, *CERTIFICATE_CAMPAIGNS, *PAIRING_CAMPAIGNS})
        },
        all_steps={
            c: steps_per_run(c) for c in sorted({*VALIDATION_CAMPAIGNS, *CERTIFICATE_CAMPAIGNS, *PAIRING_CAMPAIGNS})
        },
    script:
        "../scripts/guarantee.py"


ALL_TARGETS.extend([PSAT_JSON, PSAT_PNG, GUARANTEE_JSON, DIPS_PNG])
ALL_TARGETS.extend(equality_proof_file(c) for c in PROVED_CAMPAIGNS)

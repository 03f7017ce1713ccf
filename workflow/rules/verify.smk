# Stage 6 (fit_psat) and the guarantee for deployed controllers (DESIGN §2; issue 4).
# Included by the Snakefile, which provides the validated `config` and the list `ALL_TARGETS`.
# Nothing here reads results while the DAG is built: η is read inside the jobs that need it
# (towkite.verify.psat.read_backoff), so a dry run from clean plans everything.

import sys as _sys

from towkite.verify.psat import PSAT_JSON, verification_settings

VERIFICATION = verification_settings(config)
_CAMPAIGNS = config.get("campaigns") or {}


def _steps_per_run(campaign):
    """duration / t_e of a configured campaign (None if the config does not define it)."""
    spec = _CAMPAIGNS.get(campaign) or {}
    if "duration" not in spec:
        return None
    return int(round(float(spec["duration"]) / float(config["sim"]["t_e"])))


rule fit_psat:
    input:
        campaign=f"results/campaigns/{VERIFICATION['sweep_campaign']}.parquet",
    output:
        json=PSAT_JSON,
        png=report("results/verification/psat.png", category="Verification", subcategory="backoff"),
    params:
        # only the keys fit_psat uses, so editing the guarantee settings does not rerun it
        settings={k: VERIFICATION[k] for k in ("window_s", "eta_grid_m", "eta_override", "curve", "random_state")},
        h_min=config["kite"]["h_min"],
        t_e=config["sim"]["t_e"],
        # steps per run of the sweep (duration / t_e): a truncated run is an error naming it
        n_steps=_steps_per_run(VERIFICATION["sweep_campaign"]),
    log:
        "results/logs/fit_psat.log",
    benchmark:
        "results/benchmarks/fit_psat.tsv"
    script:
        "../scripts/fit_psat.py"


rule guarantee:
    input:
        campaigns=expand("results/campaigns/{c}.parquet", c=VERIFICATION["guarantee_campaigns"]),
    output:
        json="results/verification/guarantee.json",
    params:
        names=VERIFICATION["guarantee_campaigns"],
        expected_runs={c: _CAMPAIGNS[c]["runs"] for c in VERIFICATION["guarantee_campaigns"]
                       if c in _CAMPAIGNS and "runs" in _CAMPAIGNS[c]},
        # steps per run = duration / t_e from the config: γ_h is over the whole run, whose length must not
        # be inferred from the (possibly truncated) rows
        expected_steps={c: _steps_per_run(c) for c in VERIFICATION["guarantee_campaigns"]
                        if _steps_per_run(c) is not None},
        confidence=VERIFICATION["confidence"],
        pairs=VERIFICATION["runs_needed"],
        h_min=config["kite"]["h_min"],
        t_e=config["sim"]["t_e"],
    log:
        "results/logs/guarantee.log",
    benchmark:
        "results/benchmarks/guarantee.tsv"
    script:
        "../scripts/guarantee.py"


# Targets: only those whose campaigns the config defines (campaigns are the simulator's; until they
# are added, the rules exist but are not part of `all` — a warning says which are missing).
_missing_sweep = VERIFICATION["sweep_campaign"] not in _CAMPAIGNS
_missing_guarantee = [c for c in VERIFICATION["guarantee_campaigns"] if c not in _CAMPAIGNS]
if _missing_sweep:
    print(f"verify.smk: campaign '{VERIFICATION['sweep_campaign']}' (verification.sweep_campaign) is not in "
          "config 'campaigns'; psat.json is left out of the default targets", file=_sys.stderr)
else:
    ALL_TARGETS.extend([PSAT_JSON, "results/verification/psat.png"])
if _missing_guarantee:
    print(f"verify.smk: campaign(s) {_missing_guarantee} (verification.guarantee_campaigns) not in config "
          "'campaigns'; guarantee.json is left out of the default targets", file=_sys.stderr)
else:
    ALL_TARGETS.append("results/verification/guarantee.json")

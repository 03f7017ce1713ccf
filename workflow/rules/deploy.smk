# Deployment stage: the certified controller's C (the files its firmware was built from), a Makefile, an example,
# a README written from the data, and the certificate, as one deterministic tarball (towkite.embedded.bundle).
# Included after common.smk, which provides the validated `config`, the campaign specs, the certificates, FW_GEN_FILES
# and every path.

from towkite.embedded.bundle import BUNDLE_SOURCES

#: The deployed network: the one whose firmware size.json and timing.json the report states.
DEPLOY_MODEL = config["firmware"]["primary_model"]
#: The certificates that flew the deployed network's firmware: their images are checked against guarantee.json.
_DEPLOY_FIRMWARE_CERTS = {
    name: campaign_image(CAMPAIGNS[entry["campaign"]])
    for name, entry in VERIFICATION.certificates.items()
    if CAMPAIGNS[entry["campaign"]].source == "hil" and CAMPAIGNS[entry["campaign"]].model == DEPLOY_MODEL
}


rule deploy:
    """The deployment bundle DEPLOY_DIR/towkite-controller-<first 12 hex of weights.json's SHA-256>.tar.gz."""
    input:
        weights=model_file(DEPLOY_MODEL, "weights.json"),
        # rule train's SHA256SUMS beside it: the bundle ships the weights it lists
        sums=model_file(DEPLOY_MODEL, "SHA256SUMS"),
        sources=[f"{FIRMWARE_SRC}/src/{name}" for name in BUNDLE_SOURCES],
        generated=expand(firmware_file(DEPLOY_MODEL, "gen/{name}"), name=FW_GEN_FILES),
        makefile=f"{BUNDLE_SRC}/Makefile",
        example=f"{BUNDLE_SRC}/main.c",
        guarantee=GUARANTEE_JSON,
        size_json=firmware_file(DEPLOY_MODEL, "size.json"),
        timing=firmware_file(DEPLOY_MODEL, "timing.json"),
        images=sorted(set(_DEPLOY_FIRMWARE_CERTS.values())),
    output:
        directory(DEPLOY_DIR),
    log:
        log_file("deploy"),
    benchmark:
        benchmark_file("deploy")
    params:
        model=DEPLOY_MODEL,
        images=_DEPLOY_FIRMWARE_CERTS,
        t_e=config["sim"]["t_e"],
        ekf=config["ekf"],
        draws=config["draws"],
        h_min=config["kite"]["h_min"],
    script:
        "../scripts/deploy.py"


ALL_TARGETS.append(DEPLOY_DIR)

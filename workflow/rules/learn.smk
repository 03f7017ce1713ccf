# Deep-learning approximation of the robust NMPC: rules `train` and `onnx` (`table2` is in report.smk).
# Included by the Snakefile after common.smk, which provides the validated `config`, the path helpers, the input
# function `train_inputs` and the list `ALL_TARGETS`.
# The config helpers live in the package (towkite.policy.dataset), where they are tested.

from towkite.policy.dataset import training_campaigns, training_settings


wildcard_constraints:
    model=r"[A-Za-z0-9_\-]+",


rule train:
    """Torch MLP (L x M tanh) on the controller rows of its campaigns; early stopping on a split by run."""
    input:
        unpack(train_inputs),
    output:
        model=model_file("{model}", "model.pt"),
        weights=model_file("{model}", "weights.json"),
        metrics=model_file("{model}", "metrics.json"),
        # the SHA-256 of model.pt and weights.json, which carry no checksum of their own (towkite.integrity)
        sums=model_file("{model}", "SHA256SUMS"),
        loss=report(model_file("{model}", "loss.png"), category="Training", subcategory="{model}"),
    log:
        log_file("train", "{model}"),
    benchmark:
        benchmark_file("train", "{model}")
    threads: 1
    params:
        train=lambda wc: training_settings(config, wc.model),
        campaigns=lambda wc: training_campaigns(config, wc.model),
        specs=lambda wc: [config["campaigns"][c] for c in training_campaigns(config, wc.model)],
        # the section hashes each table must record (towkite.sim.dependencies); not the train: section
        depends=lambda wc: [campaign_depends(c) for c in training_campaigns(config, wc.model)],
        u_max=config["kite"]["u_max"],
    script:
        "../scripts/train.py"


# a second's work on one small file: on a cluster it runs on the submit host
localrules:
    onnx,


rule onnx:
    """The network of weights.json as an ONNX graph, its scalings and its clip inside (towkite.policy.onnx_graph)."""
    input:
        weights=model_file("{model}", "weights.json"),
        # the package modules the script imports, directly or through one another: an edit rewrites every model.onnx
        builder=ONNX_MODULES,
    output:
        onnx=model_file("{model}", "model.onnx"),
    log:
        log_file("onnx", "{model}"),
    benchmark:
        benchmark_file("onnx", "{model}")
    threads: 1
    script:
        "../scripts/onnx_export.py"


ALL_TARGETS.extend(model_file(model, "weights.json") for model in config.get("models") or {})
ALL_TARGETS.extend(model_file(model, "model.onnx") for model in config.get("models") or {})

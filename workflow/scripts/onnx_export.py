"""Rule onnx: weights.json → model.onnx (see towkite.policy.onnx_graph)."""

from towkite.integrity import check_sums
from towkite.policy.onnx_graph import write_onnx
from towkite.scripting import rule_logger

smk = snakemake
log = rule_logger(smk)
weights = smk.input.weights
# the network's bytes against the SHA256SUMS rule train wrote beside them (towkite.integrity)
check_sums(weights, f"retrain it: snakemake --cores 1 --force {weights}", required=True)
out = write_onnx(weights, smk.output.onnx)
log.info("model %s: %s (%d bytes) from %s", smk.wildcards.model, out, out.stat().st_size, weights)

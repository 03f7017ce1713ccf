"""Rule onnx: weights.json → model.onnx (see towkite.policy.onnx_graph)."""

from towkite.policy.onnx_graph import write_onnx
from towkite.scripting import rule_logger

smk = snakemake
log = rule_logger(smk)
out = write_onnx(smk.input.weights, smk.output.onnx)
log.info("model %s: %s (%d bytes) from %s", smk.wildcards.model, out, out.stat().st_size, smk.input.weights)

"""Snakemake rule `firmware_timing`: instruction counts on target -> timing.json, and the host round trip per HIL
step -> its benchmark (towkite.embedded.timing.firmware_timing)."""

from towkite.artifacts import write_json_atomic
from towkite.embedded.session import HilSettings
from towkite.embedded.timing import firmware_timing
from towkite.scripting import rule_logger

sm = snakemake
log = rule_logger(sm)
timing, bench = firmware_timing(
    elf=sm.input.elf, elf_q=sm.input.elf_q, weights=sm.input.weights, settings=HilSettings.from_config(sm.params.hil),
    steps=int(sm.params.timing_steps), kite=sm.params.kite, ekf=sm.params.ekf, sim=sm.params.sim,
    seed=int(sm.params.seed), draws=sm.params.draws, timing_artifact=sm.output.timing, bench_artifact=sm.output.bench)
write_json_atomic(timing, sm.output.timing)
write_json_atomic(bench, sm.output.bench)
log.info("timing %s", timing)
log.info("round trip %s", bench)

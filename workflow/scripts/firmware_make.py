"""Snakemake rule `firmware`: both ELFs (float and Q15 network), their footprint and stack high-water mark
(towkite.embedded.firmware.footprint), and their semihosting-link twins, checked against them
(towkite.embedded.firmware.semihost_images)."""

from pathlib import Path

from towkite.artifacts import write_json_atomic
from towkite.embedded.firmware import footprint, semihost_images
from towkite.embedded.session import HilSettings
from towkite.scripting import rule_logger

sm = snakemake
log = rule_logger(sm)
result = footprint(
    source_dir=sm.params.firmware_src, gen_dir=Path(sm.input.gen[0]).parent, elf=sm.output.elf,
    elf_q=sm.output.elf_q, stack_reserve=int(sm.params.stack_reserve), settings=HilSettings.from_config(sm.params.hil),
    check_steps=int(sm.params.check_steps), ekf=sm.params.ekf, artifact=sm.output.size_json)
semihost_images(
    source_dir=sm.params.firmware_src, gen_dir=Path(sm.input.gen[0]).parent, stack_reserve=int(sm.params.stack_reserve),
    images={"float": (sm.output.elf, sm.output.elf_semihost), "q15": (sm.output.elf_q, sm.output.elf_q_semihost)},
    settings=HilSettings.from_config(sm.params.hil), check_steps=int(sm.params.check_steps), ekf=sm.params.ekf)
write_json_atomic(result, sm.output.size_json)
log.info("size %s", result)

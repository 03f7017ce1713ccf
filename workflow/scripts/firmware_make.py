"""Snakemake rule `firmware`: both ELFs (float and Q15 network), their footprint and stack high-water mark."""

import logging
from pathlib import Path

import numpy as np

from towkite.artifacts import write_json_atomic
from towkite.embedded.firmware import (FOOTPRINT_TARGET_BYTES, PAPER_FOOTPRINT_BYTES, build_firmware, firmware_size,
                                    meets_targets)
from towkite.embedded.hil import HilSession

sm = snakemake  # noqa: F821
logging.basicConfig(filename=sm.log[0], level=logging.INFO, format="%(asctime)s %(message)s")
gen_dir = Path(sm.input[0]).parent
build_dir = Path(sm.output.elf).parent
ekf = sm.params.ekf
sizes = {}
for nn, elf_out in (("float", sm.output.elf), ("q15", sm.output.elf_q)):
    elf = build_firmware(gen_dir, build_dir, nn=nn, stack_reserve=int(sm.params.stack_reserve))
    assert elf == Path(elf_out).resolve(), (elf, elf_out)
    size = firmware_size(elf)
    # Stack high-water mark: a short open-loop run through every code path (controller every step).
    x0 = np.array([0.6, 0.0, 0.0, ekf["E0_init"], ekf["v0_init"]])
    with HilSession(elf, icount_shift=int(sm.params.icount_shift)) as s:
        fb = s.feedback(x0)
        for k in range(int(sm.params.check_steps)):
            fb.step(np.array([0.6 + 0.01 * np.sin(k), 0.01 * k]), k, True)
        size["stack_high_water"] = int(s.target.stats().stack_high_water)
    logging.info("%s: %s", nn, size)
    sizes[nn] = size
result = dict(sizes["float"])
result["q15"] = sizes["q15"]
# Bytes throughout; the report's kB are 1000 B (the 16 kB target = 16,000 B, the paper's 51.32 kB).
result["kB_convention"] = "1 kB = 1000 B"
result["target_total_bytes"] = FOOTPRINT_TARGET_BYTES
result["paper_total_bytes"] = PAPER_FOOTPRINT_BYTES
# A missed target is recorded and logged as a warning; it does not fail the pipeline.
result["meets_targets"] = meets_targets(
    {"total_bytes": result["total_bytes"], "q15_total_bytes": result["q15"]["total_bytes"]},
    {"total_bytes": FOOTPRINT_TARGET_BYTES, "q15_total_bytes": FOOTPRINT_TARGET_BYTES}, sm.output.size_json)
write_json_atomic(result, sm.output.size_json)

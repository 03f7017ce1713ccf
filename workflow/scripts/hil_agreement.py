"""Snakemake rule `hil_agreement`: open-loop replay of host runs on the firmware and the closed-loop Table II
thrust of every HIL campaign against its host twin (towkite.embedded.agreement.hil_agreement), every table checked
against its campaign's config entry first."""

from towkite.artifacts import write_json_atomic
from towkite.embedded.agreement import hil_agreement
from towkite.embedded.session import HilSettings
from towkite.scripting import rule_logger

sm = snakemake
log = rule_logger(sm)
# Everything comes in as rule params (never sm.config), so a change of any reruns the rule.
result = hil_agreement(
    pairs=sm.params.pairs, tables=dict(zip(sm.params.table_campaigns, sm.input.tables)), specs=sm.params.specs,
    replay_campaign=sm.params.replay_campaign, replay_runs=sm.params.replay_runs,
    elf=sm.input.elf, elf_q=sm.input.elf_q, settings=HilSettings.from_config(sm.params.hil), seed=int(sm.params.seed),
    draws=sm.params.draws, ekf=sm.params.ekf, h_min=float(sm.params.h_min), artifact=sm.output[0],
    depends=sm.params.depends)
write_json_atomic(result, sm.output[0])
log.info("wrote %s", sm.output[0])

# Firmware stage: generated C -> Cortex-M3 ELFs -> footprint and time on target; the firmware in the loop
# against the host (docs/design.md, "Stages"). Included by the Snakefile after common.smk, which provides the
# validated `config`, `ALL_TARGETS` and every path under results/ (and FIRMWARE_SRC, the firmware's sources).

import os

from towkite.embedded.agreement import hil_twin_pairs

FW_CFG = config["firmware"]
FW_MODELS = list(FW_CFG["models"])
FW_HIL = HIL_SETTINGS


wildcard_constraints:
    model=r"[A-Za-z0-9_\-]+",


rule codegen:
    input:
        weights=model_file("{model}", "weights.json"),
        # the package modules the script imports, directly or through one another: an edit of any regenerates the C
        generator=CODEGEN_MODULES,
    output:
        expand(firmware_file("{{model}}", "gen/{name}"), name=FW_GEN_FILES),
    log:
        log_file("codegen", "{model}"),
    benchmark:
        benchmark_file("codegen", "{model}")
    params:
        kite=config["kite"],
        ekf=config["ekf"],
        t_e=config["sim"]["t_e"],
    script:
        "../scripts/firmware_codegen.py"


rule firmware:
    input:
        gen=expand(firmware_file("{{model}}", "gen/{name}"), name=FW_GEN_FILES),
        makefile=f"{FIRMWARE_SRC}/Makefile",
        linker=f"{FIRMWARE_SRC}/linker.ld",
        src=FIRMWARE_SOURCES,
    output:
        elf=firmware_file("{model}", "firmware.elf"),
        elf_q=firmware_file("{model}", "firmware_q.elf"),
        elf_semihost=firmware_file("{model}", "firmware_semihost.elf"),
        elf_q_semihost=firmware_file("{model}", "firmware_q_semihost.elf"),
        size_json=firmware_file("{model}", "size.json"),
    log:
        log_file("firmware", "{model}"),
    benchmark:
        benchmark_file("firmware", "{model}")
    params:
        firmware_src=lambda wildcards, input: os.path.dirname(input.makefile),  # FIRMWARE_SRC
        stack_reserve=FW_CFG["stack_reserve"],
        check_steps=FW_CFG["check_steps"],
        hil=FW_HIL,
        ekf=config["ekf"],
    script:
        "../scripts/firmware_make.py"


rule firmware_timing:
    input:
        elf=firmware_file("{model}", "firmware.elf"),
        elf_q=firmware_file("{model}", "firmware_q.elf"),
        weights=model_file("{model}", "weights.json"),
    output:
        timing=firmware_file("{model}", "timing.json"),
        bench=HIL_ROUND_TRIP,
    log:
        log_file("firmware_timing", "{model}"),
    benchmark:
        benchmark_file("firmware_timing", "{model}")
    params:
        hil=FW_HIL,
        timing_steps=FW_CFG["timing_steps"],
        kite=config["kite"],
        ekf=config["ekf"],
        sim=config["sim"],
        seed=config["seed"],
        draws=config["draws"],
    script:
        "../scripts/firmware_timing.py"


rule firmware_summary:
    """The primary model's size.json and timing.json, checked (towkite.embedded.summary) and copied as they are."""
    input:
        size_json=firmware_file(FW_CFG["primary_model"], "size.json"),
        timing=firmware_file(FW_CFG["primary_model"], "timing.json"),
    output:
        size_json=FIRMWARE_SIZE,
        timing=FIRMWARE_TIMING,
    log:
        log_file("firmware_summary"),
    benchmark:
        benchmark_file("firmware_summary")
    script:
        "../scripts/firmware_summary.py"


ALL_TARGETS.extend(
    [
        firmware_file(m, name)
        for m in FW_MODELS
        for name in (
            "firmware.elf",
            "firmware_q.elf",
            "firmware_semihost.elf",
            "firmware_q_semihost.elf",
            "size.json",
            "timing.json",
        )
    ]
    + [FIRMWARE_SIZE, FIRMWARE_TIMING]
)


# HIL agreement: replay of host runs on the firmware (numerics) and every HIL campaign against its host twin
# (closed loop, Table II thrust). The pairs come from the config (campaigns with source: hil).
HIL_PAIRS = hil_twin_pairs(config["campaigns"])
FW_AGREE = FW_CFG.get("agreement")

if FW_AGREE and HIL_PAIRS:
    _AGREE_CAMPAIGN = FW_AGREE["campaign"]
    _AGREE_MODEL = config["campaigns"][_AGREE_CAMPAIGN]["model"]
    #: The campaigns whose tables the agreement reads, in the order of its input `tables`.
    _AGREE_TABLES = sorted({_AGREE_CAMPAIGN} | {p[k] for p in HIL_PAIRS for k in ("hil", "host")})

    rule hil_agreement:
        input:
            tables=[campaign_table(c) for c in _AGREE_TABLES],
            elf=firmware_file(_AGREE_MODEL, "firmware.elf"),
            elf_q=firmware_file(_AGREE_MODEL, "firmware_q.elf"),
        output:
            HIL_AGREEMENT,
        log:
            log_file("hil_agreement"),
        benchmark:
            benchmark_file("hil_agreement")
        params:
            pairs=HIL_PAIRS,
            table_campaigns=_AGREE_TABLES,
            # every table is checked against its campaign's config entry (towkite.sim.records.check_record)
            specs={c: config["campaigns"][c] for c in _AGREE_TABLES},
            depends={c: campaign_depends(c) for c in _AGREE_TABLES},
            replay_campaign=_AGREE_CAMPAIGN,
            replay_runs=FW_AGREE["runs"],
            hil=FW_HIL,
            draws=config["draws"],
            seed=config["seed"],
            ekf=config["ekf"],
            h_min=config["kite"]["h_min"],
        script:
            "../scripts/hil_agreement.py"

    ALL_TARGETS.append(HIL_AGREEMENT)

# Firmware stage (DESIGN §2, step 8–9; issue 5): generated C → Cortex-M3 ELFs → footprint and time on target.
# Included by the Snakefile after common.smk, which provides the validated `config` and `ALL_TARGETS`.

import glob as _glob

FW_CFG = config["firmware"]
FW_MODELS = list(FW_CFG["models"])

wildcard_constraints:
    model=r"[A-Za-z0-9_\-]+",

FW_GEN_FILES = ["ekf_model.c", "ekf_model.h", "ekf_params.h", "nn_config.h", "nn_weights.h", "nn_tanh_table.h",
                "nn_weights_q.h"]


rule codegen:
    input:
        weights="results/models/{model}/weights.json",
        # the generator's modules (the script only imports them): an edit of any regenerates the C
        generator=["src/towkite/embedded/codegen.py", "src/towkite/embedded/ekf_codegen.py",
                   "src/towkite/embedded/network_codegen.py", "src/towkite/embedded/quantize.py",
                   "src/towkite/embedded/c_text.py", "src/towkite/policy/network.py"],
    output:
        expand("results/firmware/{{model}}/gen/{name}", name=FW_GEN_FILES),
    params:
        kite=config["kite"],
        ekf=config["ekf"],
        t_e=config["sim"]["t_e"],
    log:
        "results/logs/codegen/{model}.log",
    benchmark:
        "results/benchmarks/codegen/{model}.tsv"
    script:
        "../scripts/firmware_codegen.py"


rule firmware:
    input:
        expand("results/firmware/{{model}}/gen/{name}", name=FW_GEN_FILES),
        makefile="firmware/Makefile",
        linker="firmware/linker.ld",
        src=sorted(_glob.glob("firmware/src/*.[ch]")),
    output:
        elf="results/firmware/{model}/firmware.elf",
        elf_q="results/firmware/{model}/firmware_q.elf",
        size_json="results/firmware/{model}/size.json",
    params:
        stack_reserve=FW_CFG["stack_reserve"],
        icount_shift=FW_CFG["icount_shift"],
        check_steps=FW_CFG["check_steps"],
        ekf=config["ekf"],
    log:
        "results/logs/firmware/{model}.log",
    benchmark:
        "results/benchmarks/firmware/{model}.tsv"
    script:
        "../scripts/firmware_make.py"


rule firmware_timing:
    input:
        elf="results/firmware/{model}/firmware.elf",
        elf_q="results/firmware/{model}/firmware_q.elf",
        weights="results/models/{model}/weights.json",
    output:
        timing="results/firmware/{model}/timing.json",
        bench="results/bench/hil_round_trip_{model}.json",
    params:
        firmware=FW_CFG,
        kite=config["kite"],
        ekf=config["ekf"],
        sim=config["sim"],
        seed=config["seed"],
        draws=config["draws"],
    log:
        "results/logs/firmware_timing/{model}.log",
    benchmark:
        "results/benchmarks/firmware_timing/{model}.tsv"
    script:
        "../scripts/firmware_timing.py"


rule firmware_summary:
    input:
        size_json=f"results/firmware/{FW_CFG['primary_model']}/size.json",
        timing=f"results/firmware/{FW_CFG['primary_model']}/timing.json",
    output:
        size_json="results/firmware/size.json",
        timing="results/firmware/timing.json",
    log:
        "results/logs/firmware_summary.log",
    benchmark:
        "results/benchmarks/firmware_summary.tsv"
    run:
        # An atomic copy (temporary file beside the target, then a rename): never a half-written summary.
        from pathlib import Path

        from towkite.artifacts import write_text_atomic

        with open(log[0], "w") as fh:
            for src, dst in ((input.size_json, output.size_json), (input.timing, output.timing)):
                write_text_atomic(Path(src).read_text(encoding="utf-8"), dst)
                print(f"copied {src} -> {dst}", file=fh)


ALL_TARGETS.extend(
    expand("results/firmware/{model}/{name}", model=FW_MODELS,
           name=["firmware.elf", "firmware_q.elf", "size.json", "timing.json"])
    + ["results/firmware/size.json", "results/firmware/timing.json"]
)


# HIL agreement: replay of host runs on the firmware (numerics) and every HIL campaign against its host twin
# (closed loop, Table II thrust). The pairs come from the config (campaigns with source: hil).
from towkite.embedded.hil import hil_twin_pairs

HIL_PAIRS = hil_twin_pairs(config["campaigns"])
FW_AGREE = FW_CFG.get("agreement")

if FW_AGREE and HIL_PAIRS:
    _AGREE_MODEL = config["campaigns"][FW_AGREE["campaign"]]["model"]

    rule hil_agreement:
        input:
            tables=sorted({f"results/campaigns/{p[k]}.parquet" for p in HIL_PAIRS for k in ("hil", "host")}),
            replay=f"results/campaigns/{FW_AGREE['campaign']}.parquet",
            elf=f"results/firmware/{_AGREE_MODEL}/firmware.elf",
            elf_q=f"results/firmware/{_AGREE_MODEL}/firmware_q.elf",
        output:
            "results/hil/agreement.json",
        params:
            pairs=HIL_PAIRS,
            agreement=FW_AGREE,
            icount_shift=FW_CFG["icount_shift"],
            timeout_s=FW_CFG["timeout_s"],
            replay_campaign=config["campaigns"][FW_AGREE["campaign"]],
            draws=config["draws"],
            seed=config["seed"],
            ekf=config["ekf"],
            kite=config["kite"],
        log:
            "results/logs/hil_agreement.log",
        benchmark:
            "results/benchmarks/hil_agreement.tsv"
        script:
            "../scripts/hil_agreement.py"

    ALL_TARGETS.append("results/hil/agreement.json")

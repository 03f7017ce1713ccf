# Config validation, the default targets, where every artifact lives and the rules' input functions; the Snakefile
# includes it first, and the other rule files take from it what they do not define themselves. This file is the one
# home of the paths under results/ and of the sources' locations (the firmware's, the package's, config/README.md);
# the library gets them as arguments and never spells them.

import glob
import os

from towkite.campaign import BACKOFF, CampaignSpec, check_campaigns
from towkite.config_limits import check_limits
from towkite.config_yaml import check_config_files, check_config_overrides
from towkite.configuration import check_references, validate_config
from towkite.embedded.session import HilSettings
from towkite.pinning import pin_environment
from towkite.policy.dataset import initial_model, training_campaigns
from towkite.report.document import template_path
from towkite.report.settings import report_settings
from towkite.scripting import imported_sources
from towkite.sim.dependencies import SIMULATOR_VERSION, campaign_dependencies, campaign_sections
from towkite.verify.certificates import check_certification, check_fresh_draws
from towkite.verify.equality import proving_campaigns
from towkite.verify.ledger import read_ledger
from towkite.verify.settings import VerificationSettings

# The same bits on every processor: torch, MKL, numpy and glibc's libm pick their code by the processor, and their
# AVX2/FMA/AVX-512 paths round differently. Every job starts on the paths every x86-64-v2 processor takes
# (towkite.pinning), whatever the user's shell sets; the scripts that make bits refuse to run otherwise. Here, so
# that every rule file, included with this one, runs its jobs pinned.
pin_environment()

# The config files (and --config values) read again, refusing a key given twice (Snakemake's loader keeps the
# last one silently); then the closed schema, strictly (integers are integers, numbers are finite, patterns match
# whole names), every name the config refers to, and the values that must fit together.
check_config_files([*map(str, workflow.overwrite_configfiles or ()), *map(str, workflow.configfiles)])
check_config_overrides(workflow.config_settings.config_args or ())
validate_config(config, workflow.source_path("../schemas/config.schema.yaml"))
check_references(config)
check_limits(config)

#: Campaign specs, checked once while the DAG is built (a bad value fails naming its key).
CAMPAIGNS = {name: CampaignSpec.from_config(name, cfg) for name, cfg in config["campaigns"].items()}
check_campaigns(CAMPAIGNS, config["sim"]["t_e"])

#: The verification section as a typed settings object.
VERIFICATION = VerificationSettings.from_config(config["verification"])
#: The RNMPC campaigns whose dips propose the certified η, and the campaigns validating each network step.
DIP_CAMPAIGNS = tuple(VERIFICATION.certified["dip_campaigns"])
VALIDATION_CAMPAIGNS = tuple(name for name, spec in CAMPAIGNS.items() if spec.role == "validation")
#: What every HIL session reads from the config (towkite.embedded.session.HilSettings).
HIL_SETTINGS = {k: config["firmware"][k] for k in HilSettings.CONFIG_KEYS}
#: Campaigns that fly the firmware's C natively: each stands on an equality proof against the images under QEMU.
NATIVE_CAMPAIGNS = tuple(name for name, spec in CAMPAIGNS.items() if spec.source == "native")
#: The campaigns the certificates fly (each once: statements on the same runs share it), and the RNMPC pairings
#: their thrust claims compare with.
CERTIFICATE_CAMPAIGNS = tuple(dict.fromkeys(e["campaign"] for e in VERIFICATION.certificates.values()))
#: Native campaign -> the campaign whose proof it stands on: a certificate's own; a validation's, a certificate
#: campaign's that flies the same computation (towkite.verify.equality.proving_campaigns), else its own.
PROVEN_BY = proving_campaigns(CAMPAIGNS, CERTIFICATE_CAMPAIGNS)
#: The native campaigns with an equality proof of their own (rule equality_proof).
PROVED_CAMPAIGNS = tuple(dict.fromkeys(PROVEN_BY.values()))
#: The native campaigns the guarantee evaluates (validations and certificates) -> the proof each stands on.
EVALUATED_PROOFS = {
    c: PROVEN_BY[c] for c in NATIVE_CAMPAIGNS if c in VALIDATION_CAMPAIGNS or c in CERTIFICATE_CAMPAIGNS
}
PAIRING_CAMPAIGNS = tuple(
    dict.fromkeys(e["reference"] for e in VERIFICATION.certificates.values() if e.get("reference"))
)
#: The certificate ledger (read, never written): registered statements, their results, the spent draw sets.
LEDGER = read_ledger(VERIFICATION.ledger)
# a certificate's draws must be fresh, by seeding key: no other campaign, no other certificate, nothing the ledger
# spent, and no statement the ledger registered on them but this one
check_fresh_draws(VERIFICATION.certificates, config["campaigns"], DIP_CAMPAIGNS, LEDGER, VERIFICATION.family)
check_certification(config)

#: Final targets of `rule all`; each rule file extends it with what it makes.
ALL_TARGETS = []

RESULTS = "results"
#: The firmware's C sources, linker script and Makefile (generated files go under results/firmware/).
FIRMWARE_SRC = "firmware"
#: The firmware's C files, which the images and the native loop's host library are compiled from.
FIRMWARE_SOURCES = sorted(glob.glob(f"{FIRMWARE_SRC}/src/*.[ch]"))
#: The package's sources, of which rule codegen tracks the modules its script imports.
PACKAGE_SRC = "src"
#: The closed loop in C around the firmware's host build that native campaigns fly (towkite.embedded.native).
NATIVE_LOOP_C = f"{PACKAGE_SRC}/towkite/embedded/csrc/native_loop.c"
#: The decisions the paper leaves open, a source file of the repository (read by the report).
README_MD = "config/README.md"
#: The deployment bundle's own sources: its Makefile and example main.c (towkite.embedded.bundle).
BUNDLE_SRC = f"{FIRMWARE_SRC}/bundle"


def campaign_shard(campaign, shard):
    """One shard of a campaign (a wildcard pattern when given "{campaign}", "{shard}")."""
    return f"{RESULTS}/campaigns/{campaign}/shard-{shard}.parquet"


def campaign_table(campaign):
    """The merged table of a campaign."""
    return f"{RESULTS}/campaigns/{campaign}.parquet"


def model_file(model, name):
    """An artifact of a trained network: model.pt, weights.json, metrics.json, loss.png (rule train), model.onnx
    (rule onnx)."""
    return f"{RESULTS}/models/{model}/{name}"


def firmware_file(model, name):
    """An artifact of a network's firmware: firmware.elf, firmware_q.elf (the UART images a chip runs), their
    semihosting-link twins firmware_semihost.elf, firmware_q_semihost.elf (emulator only), size.json, timing.json,
    gen/<file>."""
    return f"{RESULTS}/firmware/{model}/{name}"


def network_image(spec, link):
    """A campaign's network's firmware image (float, or Q15 for nnq) for ``link``: semihost or uart."""
    network = "firmware_q" if spec.controller == "nnq" else "firmware"
    return firmware_file(spec.model, f"{network}{'_semihost' if link == 'semihost' else ''}.elf")


def campaign_image(spec):
    """The firmware image a HIL campaign flies: its network's for config firmware.campaign_link."""
    return network_image(spec, config["firmware"]["campaign_link"])


def log_file(rule, *detail):
    """The log of a job: results/logs/<rule>[/<detail>...].log."""
    return os.path.join(RESULTS, "logs", rule, *detail) + ".log"


def benchmark_file(rule, *detail):
    """Snakemake's benchmark of a job: results/benchmarks/<rule>[/<detail>...].tsv (read by pipeline_bench)."""
    return os.path.join(RESULTS, "benchmarks", rule, *detail) + ".tsv"


BENCHMARKS = f"{RESULTS}/benchmarks"
PSAT_JSON = f"{RESULTS}/verification/psat.json"
PSAT_PNG = f"{RESULTS}/verification/psat.png"
GUARANTEE_JSON = f"{RESULTS}/verification/guarantee.json"


def equality_proof_file(campaign):
    """A native campaign's equality proof (a wildcard pattern when given "{campaign}")."""
    return f"{RESULTS}/verification/equality/{campaign}.json"


DIPS_PNG = f"{RESULTS}/verification/dips.png"
TABLE2_CSV = f"{RESULTS}/tables/table2.csv"
TABLE2_MD = f"{RESULTS}/tables/table2.md"
HIL_AGREEMENT = f"{RESULTS}/hil/agreement.json"
FIRMWARE_SIZE = f"{RESULTS}/firmware/size.json"
FIRMWARE_TIMING = f"{RESULTS}/firmware/timing.json"
FIGURES = f"{RESULTS}/figures"
PIPELINE_BENCH = f"{RESULTS}/bench/pipeline.json"
NMPC_BENCH = f"{RESULTS}/bench/nmpc.json"
NMPC_QUALITY = f"{RESULTS}/bench/nmpc_quality.json"
NN_BENCH = f"{RESULTS}/bench/nn.json"
HIL_ROUND_TRIP = f"{RESULTS}/bench/hil_round_trip_{{model}}.json"
REPORT_PDF = f"{RESULTS}/report/report.pdf"
REPORT_TYP = f"{RESULTS}/report/report.typ"
REPORT_JSON = f"{RESULTS}/report/report.json"
#: The generated sources of a network's firmware, under firmware_file(model, "gen/<name>") (rule codegen makes them;
#: rule firmware builds from them and rule deploy ships them).
FW_GEN_FILES = [
    "ekf_model.c",
    "ekf_model.h",
    "ekf_params.h",
    "nn_config.h",
    "nn_weights.h",
    "nn_tanh_table.h",
    "nn_weights_q.h",
]
#: The deployment bundle's directory: towkite-controller-<first 12 hex of weights.json's SHA-256>.tar.gz and
#: bundle.json naming it (the name depends on the trained weights, so the directory is the rule's output).
DEPLOY_DIR = f"{RESULTS}/deploy"
KITE_GIF = f"{FIGURES}/kite.gif"

#: The package modules the C generator's script imports, directly or through one another: inputs of rule codegen,
#: so that an edit of any of them regenerates the C.
CODEGEN_MODULES = imported_sources(workflow.source_path("../scripts/firmware_codegen.py"), PACKAGE_SRC)
#: Likewise the modules of the ONNX builder's script: inputs of rule onnx, so that an edit rewrites every model.onnx.
ONNX_MODULES = imported_sources(workflow.source_path("../scripts/onnx_export.py"), PACKAGE_SRC)


# ----------------------------------------------------------------------------------- input functions
def simulate_inputs(wildcards):
    """The artifacts a shard reads: the firmware image (HIL), the network (host nn), the network's generated C and
    the firmware's sources (native, whose table records the weights' hash), psat.json (eta: backoff), and the table
    of the campaign it selects its runs from (select)."""
    spec = CAMPAIGNS[wildcards.campaign]
    inputs = {}
    if spec.source == "hil":
        inputs["elf"] = campaign_image(spec)
    elif spec.source == "native":
        inputs["weights"] = model_file(spec.model, "weights.json")
        inputs["gen"] = [firmware_file(spec.model, f"gen/{name}") for name in FW_GEN_FILES]
        inputs["firmware_src"] = FIRMWARE_SOURCES
        inputs["native_loop"] = NATIVE_LOOP_C
    elif spec.controller == "nn":
        inputs["weights"] = model_file(spec.model, "weights.json")
    if spec.eta == BACKOFF:
        inputs["psat"] = PSAT_JSON
    if spec.select is not None:
        inputs["select_from"] = campaign_table(spec.select)
    return inputs


def simulate_params(wildcards):
    """Every config value a shard depends on, so that changing one reruns exactly the affected shards.

    The NMPC settings matter to RNMPC campaigns only: retuning the network leaves them alone, and changing
    the NMPC leaves the network campaigns alone (their dependence on it goes through the trained weights).
    The sections are towkite.sim.dependencies.campaign_sections; ``simulator`` is the simulator's version.
    """
    spec = CAMPAIGNS[wildcards.campaign]
    params = {
        "spec": config["campaigns"][wildcards.campaign],
        "shared": campaign_sections(config, wildcards.campaign),
        "simulator": SIMULATOR_VERSION,
    }
    if spec.source == "native":  # the directory of the firmware's sources (its src/ is compiled)
        params["firmware_dir"] = FIRMWARE_SRC
    if spec.select is not None:  # the table it selects its runs from, checked before it is read
        params["select"] = {"spec": config["campaigns"][spec.select], "depends": campaign_depends(spec.select)}
    return params


def equality_inputs(wildcards):
    """What a native campaign's equality proof reads: its table, its network's semihosting and UART images (float
    or Q15), and psat.json when it flies the backoff."""
    spec = CAMPAIGNS[wildcards.campaign]
    inputs = {
        "table": campaign_table(wildcards.campaign),
        "semihost": network_image(spec, "semihost"),
        "uart": network_image(spec, "uart"),
    }
    if spec.eta == BACKOFF:
        inputs["psat"] = PSAT_JSON
    return inputs


def equality_counts(campaign):
    """Runs of ``campaign`` the proof flies on each link: firmware.equality's, at most the campaign's runs."""
    runs, equality = CAMPAIGNS[campaign].runs, config["firmware"]["equality"]
    return {"semihost": min(runs, equality["runs"]), "uart": min(runs, equality["uart_runs"])}


def campaign_depends(campaign):
    """The section hashes a table of ``campaign`` must record (towkite.sim.dependencies.campaign_dependencies)."""
    return campaign_dependencies(config["campaigns"][campaign], campaign_sections(config, campaign))


def network_of(campaign):
    """The file a network campaign's table records the SHA-256 of: weights.json (host) or the firmware image (HIL)."""
    spec = CAMPAIGNS[campaign]
    if spec.source == "hil":
        return campaign_image(spec)
    return model_file(spec.model, "weights.json") if spec.controller == "nn" or spec.source == "native" else None


def train_inputs(wildcards):
    """The model's training campaigns, and the model.pt it starts from when it has an ``init``."""
    inputs = {"campaigns": [campaign_table(c) for c in training_campaigns(config, wildcards.model)]}
    init = initial_model(config, wildcards.model)
    if init:
        inputs["init"] = model_file(init, "model.pt")
    return inputs


def weights_of(campaign):
    """The weights.json of a network campaign's model (host or firmware), None for the NMPC."""
    spec = CAMPAIGNS[campaign]
    return model_file(spec.model, "weights.json") if spec.model else None


def steps_per_run(campaign):
    """duration / t_e of a configured campaign: the length every run of its table must have."""
    return int(round(float(config["campaigns"][campaign]["duration"]) / float(config["sim"]["t_e"])))


# ---------------------------------------------------------------- the report's inputs (its rules: report.smk)
#: Optional inputs of the report: name -> (path, what makes it when no rule of this workflow does).
REPORT_OPTIONAL = {
    "nmpc_bench": (NMPC_BENCH, "make bench"),
    "nn_bench": (NN_BENCH, "make bench"),
    "nmpc_quality": (
        NMPC_QUALITY,
        f"python -m towkite.tools.nmpc_quality --config config/config.yaml --out {NMPC_QUALITY}",
    ),
    "hil_agreement": (
        HIL_AGREEMENT,
        "rule `hil_agreement` (workflow/rules/firmware.smk), which runs when the "
        "config has HIL campaigns and firmware.agreement",
    ),
}
#: The report section as checked settings (towkite.report.settings).
REPORT = report_settings(config["report"], REPORT_OPTIONAL)
#: The networks, in the config's order.
MODELS = list(config.get("models") or {})
#: The campaigns of Fig. 2 and Fig. 3: "rnmpc" and "nn" -> campaign name.
FIGURE_CAMPAIGNS = REPORT["figure_campaigns"]


def _figure_outputs():
    """Outputs of the figures rule, only those the config can feed."""
    campaigns = config["campaigns"]
    out = {}
    if all(FIGURE_CAMPAIGNS.get(k) in campaigns for k in ("rnmpc", "nn")):
        out["fig_trajectory"] = f"{FIGURES}/fig2_trajectory.png"
        out["fig_timeseries"] = f"{FIGURES}/fig3_timeseries.png"
    if VERIFICATION.sweep_campaign in campaigns:
        out["fig_eta_sweep"] = f"{FIGURES}/eta_sweep.png"  # a copy of psat.png (one rendering)
        out["fig_dips"] = f"{FIGURES}/dips.png"  # a copy of the guarantee's dips.png
    for model in MODELS:
        out[f"fig_loss_{model}"] = f"{FIGURES}/loss_{model}.png"
    return out


#: Output name -> path of every figure the figures rule makes.
FIGURE_OUTPUTS = _figure_outputs()


def figure_inputs():
    """Named inputs of rule `figures` (the tables of Fig. 2 and 3, the PNGs it copies)."""
    inputs = {}
    if "fig_trajectory" in FIGURE_OUTPUTS:
        inputs["camp_rnmpc"] = campaign_table(FIGURE_CAMPAIGNS["rnmpc"])
        inputs["camp_nn"] = campaign_table(FIGURE_CAMPAIGNS["nn"])
    if "fig_eta_sweep" in FIGURE_OUTPUTS:
        inputs["psat_png"] = PSAT_PNG
        inputs["dips_png"] = DIPS_PNG
    for model in MODELS:
        inputs[f"loss_{model}"] = model_file(model, "loss.png")
    return inputs


def report_tables():
    """The campaign tables the figures and the report read: input name -> its campaign and config entry."""
    campaigns = config["campaigns"]
    names = {
        "camp_rnmpc": FIGURE_CAMPAIGNS["rnmpc"],
        "camp_nn": FIGURE_CAMPAIGNS["nn"],
        "camp_speed": REPORT["speed_campaign"],
    }
    return {
        k: {"campaign": c, "spec": campaigns[c], "depends": campaign_depends(c)}
        for k, c in names.items()
        if c in campaigns
    }


def _made_by_a_rule(path):
    return any(r.is_producer(path) for r in workflow.rules if r.name not in ("all", "report"))


def report_inputs(wildcards):
    """Named inputs of rule `report`. Evaluated when the DAG is built, after every rule file is parsed."""
    camps = config["campaigns"]
    # the template is package data: its absolute path, the same for every copy of the workflow that imports the
    # same package (a path relative to the working directory would change with the copy and rerun the report)
    inputs = {"table2": TABLE2_CSV, "pipeline": PIPELINE_BENCH, "template": str(template_path())}
    inputs.update(FIGURE_OUTPUTS)
    if VERIFICATION.sweep_campaign in camps:
        inputs["psat"] = PSAT_JSON
    guarantee = VERIFICATION.guarantee_campaigns
    if guarantee and all(c in camps for c in guarantee):
        inputs["guarantee"] = GUARANTEE_JSON
    for model in MODELS:
        inputs[f"metrics_{model}"] = model_file(model, "metrics.json")
    for key in ("rnmpc", "nn"):
        if FIGURE_CAMPAIGNS.get(key) in camps:
            inputs[f"camp_{key}"] = campaign_table(FIGURE_CAMPAIGNS[key])
    if REPORT["speed_campaign"] in camps:
        inputs["camp_speed"] = campaign_table(REPORT["speed_campaign"])
    if config.get("firmware"):
        inputs["fw_size"] = FIRMWARE_SIZE
        inputs["fw_timing"] = FIRMWARE_TIMING
        inputs["fw_round_trip"] = HIL_ROUND_TRIP.format(model=config["firmware"]["primary_model"])
    for name, (path, _how) in REPORT_OPTIONAL.items():
        if name in REPORT["require"] or _made_by_a_rule(path):
            inputs[name] = path
    if os.path.exists(README_MD):
        inputs["readme"] = README_MD
    inputs.update(deployed_artifacts())
    return inputs


def deployed_artifacts():
    """What the certificates fly, hashed in the report's provenance: ``deployed_weights`` (the host certificate's
    network) and ``deployed_image`` (the HIL certificate's firmware image)."""
    out = {}
    for entry in VERIFICATION.certificates.values():
        spec = CAMPAIGNS.get(entry["campaign"])
        if spec is None or spec.model is None:
            continue
        if spec.source == "hil":
            out.setdefault("deployed_image", campaign_image(spec))
        out.setdefault("deployed_weights", model_file(spec.model, "weights.json"))
    return out


def report_producers(wildcards, input):
    """What makes each input of rule `report`, for the message of a missing one."""
    out = {}
    for name, path in input.items():
        rules = [r for r in workflow.rules if r.name not in ("all", "report") and r.is_producer(path)]
        if rules:
            out[name] = f"rule `{rules[0].name}` ({os.path.relpath(rules[0].snakefile)})"
        elif name in REPORT_OPTIONAL:
            out[name] = REPORT_OPTIONAL[name][1]
        else:
            out[name] = "the repository (a source file, not an artifact)"
    return out


def report_context(wildcards, input):
    """The config facts the report states (towkite.report.data.ReportContext)."""
    firmware = config.get("firmware") or {}
    return {
        "campaigns": config["campaigns"],
        "models": MODELS,
        "t_e": config["sim"]["t_e"],
        "h_min": config["kite"]["h_min"],
        "horizon": config["nmpc"]["horizon"],
        "solver": config["nmpc_solver"]["name"],
        "layers": config["train"]["layers"],
        "width": config["train"]["width"],
        "features": config["train"]["features"],
        "firmware_model": firmware.get("primary_model"),
        "readme": README_MD,
        "absent": {name: how for name, (_path, how) in REPORT_OPTIONAL.items() if name not in input.keys()},
    }

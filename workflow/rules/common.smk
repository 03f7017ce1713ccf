# Shared by every rule file: config validation, the list of default targets, and where every artifact lives.
# This file is the one home of the paths under results/ and of the firmware sources' location; the library
# gets them as arguments and never spells them.

from towkite.campaign import CampaignSpec, check_campaigns
from towkite.configuration import check_references, validate_config

# The closed schema, strictly (integers are integers, numbers are finite), then every name the config refers to.
validate_config(config, workflow.source_path("../schemas/config.schema.yaml"))
check_references(config)

#: Campaign specs, checked once while the DAG is built (a bad value fails naming its key).
CAMPAIGNS = {name: CampaignSpec.from_config(name, cfg) for name, cfg in config["campaigns"].items()}
check_campaigns(CAMPAIGNS, config["sim"]["t_e"])

#: Final targets of `rule all`; each rule file extends it with what it makes.
ALL_TARGETS = []

RESULTS = "results"
#: The firmware's C sources, linker script and Makefile (generated files go under results/firmware/).
FIRMWARE_SRC = "firmware"


def campaign_shard(campaign, shard):
    """One shard of a campaign (a wildcard pattern when given "{campaign}", "{shard}")."""
    return f"{RESULTS}/campaigns/{campaign}/shard-{shard}.parquet"


def campaign_table(campaign):
    """The merged table of a campaign."""
    return f"{RESULTS}/campaigns/{campaign}.parquet"


def model_file(model, name):
    """An artifact of a trained network: model.pt, weights.json, metrics.json, loss.png."""
    return f"{RESULTS}/models/{model}/{name}"


def firmware_file(model, name):
    """An artifact of a network's firmware: firmware.elf, firmware_q.elf, size.json, timing.json, gen/<file>."""
    return f"{RESULTS}/firmware/{model}/{name}"


def log_file(rule, *detail):
    """The log of a job: results/logs/<rule>[/<detail>...].log."""
    return "/".join([f"{RESULTS}/logs", rule, *detail]) + ".log"


def benchmark_file(rule, *detail):
    """Snakemake's benchmark of a job: results/benchmarks/<rule>[/<detail>...].tsv (read by pipeline_bench)."""
    return "/".join([f"{RESULTS}/benchmarks", rule, *detail]) + ".tsv"


BENCHMARKS = f"{RESULTS}/benchmarks"
PSAT_JSON = f"{RESULTS}/verification/psat.json"
PSAT_PNG = f"{RESULTS}/verification/psat.png"
GUARANTEE_JSON = f"{RESULTS}/verification/guarantee.json"
TABLE2_CSV = f"{RESULTS}/tables/table2.csv"
TABLE2_MD = f"{RESULTS}/tables/table2.md"
HIL_AGREEMENT = f"{RESULTS}/hil/agreement.json"
FIRMWARE_SIZE = f"{RESULTS}/firmware/size.json"
FIRMWARE_TIMING = f"{RESULTS}/firmware/timing.json"
FIGURES = f"{RESULTS}/figures"
PIPELINE_BENCH = f"{RESULTS}/bench/pipeline.json"
NMPC_BENCH = f"{RESULTS}/bench/nmpc.json"
NN_BENCH = f"{RESULTS}/bench/nn.json"
HIL_ROUND_TRIP = f"{RESULTS}/bench/hil_round_trip_{{model}}.json"
REPORT_PDF = f"{RESULTS}/report/report.pdf"
REPORT_TYP = f"{RESULTS}/report/report.typ"
REPORT_JSON = f"{RESULTS}/report/report.json"

# Shared by every rule file: config validation and the list of default targets.

from snakemake.utils import validate

from towkite.campaign import CampaignSpec, check_campaigns

validate(config, schema="../schemas/config.schema.yaml")

#: Campaign specs, checked once while the DAG is built (a bad value fails naming its key).
CAMPAIGNS = {name: CampaignSpec.from_config(name, cfg) for name, cfg in config["campaigns"].items()}
check_campaigns(CAMPAIGNS, config["sim"]["t_e"])

#: Final targets of `rule all`; each rule file extends it with what it makes.
ALL_TARGETS = []

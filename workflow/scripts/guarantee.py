"""Rule guarantee: Clopper–Pearson bounds per listed campaign, the certificates and the network's progress."""

from towkite.artifacts import read_json_checked
from towkite.pinning import require_pinned
from towkite.scripting import rule_logger
from towkite.sim.records import check_record, file_sha256
from towkite.verify.certificates import certification, plot_dips
from towkite.verify.figure_eight import FigureEightRule
from towkite.verify.guarantee import guarantee_from_files
from towkite.verify.labels import read_campaign
from towkite.verify.ledger import read_ledger

require_pinned("rule guarantee")  # the same bits on every processor (towkite.pinning)
smk = snakemake
log = rule_logger(smk)
names, paths = list(smk.params.names), list(smk.input.campaigns)
if len(names) != len(paths):
    raise ValueError(f"{len(names)} campaign names but {len(paths)} input tables")
for name, path in zip(names, paths):
    check_record(path, name, smk.params.specs[name], depends=smk.params.depends[name])
evaluated = dict(zip(smk.params.certificate_campaigns, smk.input.certificates, strict=True))
evaluated.update(zip(smk.params.validation, smk.input.validation, strict=True))
pairings = dict(zip(smk.params.pairings, smk.input.pairings, strict=True))
psat = read_json_checked(smk.input.psat, "rule fit_psat", required=("eta", "rule"))
proofs = {}
for path in smk.input.equality:  # a native table counts only with an equality proof (towkite.verify.equality)
    proof = read_json_checked(path, "rule equality_proof", required=("campaign", "equal", "runs"))
    if proof["campaign"] not in evaluated or proof["equal"] is not True or int(proof["runs"]["semihost"]) < 1:
        raise ValueError(f"{path} proves nothing for a campaign of this certification ({proof['campaign']!r}, "
                         f"equal {proof['equal']!r}, runs {proof['runs']!r}); rerun rule equality_proof")
    proofs[proof["campaign"]] = path
for campaign, prover in smk.params.proven_by.items():  # each native campaign's proof: its own or its certificate's
    if prover not in proofs:
        raise ValueError(f"native campaign {campaign!r} stands on the equality proof of {prover!r}, which is not among "
                         f"the inputs {sorted(proofs)}; rerun rule equality_proof")
    if prover != campaign:
        log.info("%s stands on the equality proof of %s (the same computation)", campaign, prover)

def _backoff(campaign):
    # the η a backoff campaign must have flown: psat.json's
    return float(psat["eta"]) if smk.params.all_specs[campaign]["eta"] == "backoff" else None


def _network(campaign):
    # the hash the table must record: of the network the certificate is about
    path = smk.params.networks.get(campaign)
    return file_sha256(path) if path else None


recorded = {c: _network(c) for c in evaluated}  # each file hashed once
# a HIL certificate's table records its firmware image's hash, which the ledger's registration may state
images = {c: recorded[c] if smk.params.all_specs[c]["source"] == "hil" else None for c in evaluated}
records = {c: check_record(path, c, smk.params.all_specs[c], eta_used=_backoff(c), network_sha256=recorded[c],
                           depends=smk.params.depends[c])
           for c, path in evaluated.items()}
# a certificate names its network by its weights.json (the same bytes in every checkout)
for campaign, weights in smk.params.weights.items():
    records[campaign] = {**records[campaign], "network_sha256": file_sha256(weights) if weights else None}
for c, path in pairings.items():  # the RNMPC flies the deployed η: psat.json's backoff
    records[c] = check_record(path, c, smk.params.all_specs[c], eta_used=_backoff(c), depends=smk.params.depends[c])
# the columns the claims read: thrust_kN where a thrust claim compares a certificate with its pairing
thrust = {c for e in smk.params.certificates.values() if e.get("reference") for c in (e["campaign"], e["reference"])}
tables = {c: read_campaign(path, ["run", "t", "height_m", "eta", "psi", *(["thrust_kN"] if c in thrust else [])])
          for c, path in evaluated.items()}
tables.update({c: read_campaign(path, ["run", "t", "thrust_kN"]) for c, path in pairings.items()})
figure_eight = FigureEightRule.from_config(smk.params.figure_eight)
extra = certification(
    smk.params.certificates, tables, records, smk.params.all_specs, smk.params.all_steps, smk.params.validation,
    smk.params.joint, psat, h_min=float(smk.params.h_min), t_e=float(smk.params.t_e),
    ledger=read_ledger(smk.input.ledger), family=smk.params.family, images=images, figure_eight=figure_eight,
)
for entry in (*extra["certificates"], *extra["progress"]):
    fig = entry["figure_eight"]
    log.info("%s: %d of %d runs lost the figure-eight (%d never turned, %d looped)",
             entry.get("campaign") or entry["name"], fig["lost"], fig["runs"], fig["no_figure"], fig["looping"])
for cert in extra["certificates"]:
    where = (f"reproduces ledger row {cert['ledger_row']}" if cert["registered"]
             else "not the registered controller: an unregistered attempt")
    log.info("certificate %s: %d/%d satisfied, p_sat >= %.5f at delta %g, %s; %s", cert["name"], cert["satisfied"],
             cert["runs"], cert["p_sat_lower"], cert["delta"], "passed" if cert["passed"] else "FAILED", where)
    if cert["reproduces"] is False:
        log.warning("certificate %s differs from its ledger result (row %d): %d violated, the ledger says %d",
                    cert["name"], cert["ledger_result"]["row"], cert["runs"] - cert["satisfied"],
                    cert["ledger_result"]["violated"])
# which equality proof each native campaign stands on (towkite.verify.equality.proving_campaigns)
extra["equality_proofs"] = dict(sorted(smk.params.proven_by.items()))
plot_dips(psat, extra, smk.output.png)
guarantee_from_files(
    dict(zip(names, paths)),
    smk.output.json,
    h_min=float(smk.params.h_min),
    confidence=float(smk.params.confidence),
    pairs=list(smk.params.pairs),
    t_e=float(smk.params.t_e),
    expected_runs=dict(smk.params.expected_runs),
    expected_steps=dict(smk.params.expected_steps),
    extra=extra,
    figure_eight=figure_eight,
)

"""What a campaign table depends on: the config sections its shards were flown with and the simulator's version.

A shard of campaign ``c`` is a function of ``campaigns.c`` (its spec), the ``seed``, the ``kite``, ``sim``,
``ekf`` and ``draws`` sections, the ``nmpc`` section and the flying solver's part of ``nmpc_solver`` (its
``name`` and its options, not the reference solvers') when an RNMPC flies or labels it, the HIL subset of
``firmware`` when it flies under QEMU, the simulator's code (:data:`SIMULATOR_VERSION`), and the files it reads
(the network, ``psat.json``, the table it selects its runs from), whose hashes its record states apart
(:mod:`towkite.sim.records`). :func:`campaign_sections` names those config sections; they are the parameters of
rule ``simulate`` (so that changing one reruns exactly the shards that depend on it) and, hashed per section
(:func:`section_hashes`), the ``depends`` of every shard's and merged table's record, which merge, training and
every reader of the tables compare with the current config's.

The ``train`` and ``models`` sections are not among them: a network campaign depends on them through its
network's hash only, and an RNMPC campaign not at all, so that retraining leaves the RNMPC campaigns valid.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from towkite.integrity import canonical_json, sha256_hex

__all__ = ["SIMULATOR_VERSION", "SHARED_SECTIONS", "HIL_FIRMWARE_KEYS", "campaign_sections", "section_hashes",
           "campaign_dependencies", "section_label"]

#: Version of the closed-loop simulator (plant, noise and draws, EKF, the controllers, the NMPC and its solver,
#: the HIL session): a constant, not a hash of the source files. Bump it with a change of that code that changes
#: the rows of a campaign table; it is a parameter of rule ``simulate``, so bumping it reruns every shard, and a
#: table recorded with another version is refused. A hash of the sources would either rerun two thirds of the
#: pipeline for a comment or a refactor (as a parameter) or refuse every table after one (as a check only), and
#: the simulator's sources are half the package; the version states the claim that matters: same rows.
SIMULATOR_VERSION = 1
#: The config sections every shard depends on, whatever its controller.
SHARED_SECTIONS = ("seed", "kite", "sim", "ekf", "draws")
#: The keys of ``firmware`` a HIL shard depends on (the emulator and the link; the image is hashed as a file).
HIL_FIRMWARE_KEYS = ("icount_shift", "timeout_s", "clock_mhz", "cpi_assumed", "reply_poll_s", "campaign_link")
#: Name of the section of the campaign's own spec, and of the simulator's version, in a record's ``depends``.
SPEC_SECTION, CODE_SECTION = "campaign", "code"


def campaign_sections(config: Mapping[str, Any], campaign: str) -> dict[str, Any]:
    """The config sections the shards of ``campaign`` are flown with (the ``shared`` params of rule simulate).

    Parameters
    ----------
    config : mapping
        The validated config.
    campaign : str
        A campaign of ``config["campaigns"]``.

    Returns
    -------
    dict
        Section name → its value: the :data:`SHARED_SECTIONS`, ``nmpc`` and ``nmpc_solver`` (its ``name`` and
        that solver's options) for a campaign an RNMPC flies or labels, and ``firmware`` (its
        :data:`HIL_FIRMWARE_KEYS`) for a HIL campaign.
    """
    spec = config["campaigns"][campaign]
    sections = {key: config[key] for key in SHARED_SECTIONS}
    if spec.get("controller") == "rnmpc" or spec.get("label") == "rnmpc":
        sections["nmpc"] = config["nmpc"]
        solver = config["nmpc_solver"]
        sections["nmpc_solver"] = {"name": solver["name"], solver["name"]: solver[solver["name"]]}
    if spec.get("source") == "hil":
        sections["firmware"] = {k: v for k, v in config["firmware"].items() if k in HIL_FIRMWARE_KEYS}
    return sections


def section_hashes(sections: Mapping[str, Any]) -> dict[str, str]:
    """SHA-256 (hex) of each section's canonical JSON (:func:`towkite.integrity.canonical_json`)."""
    return {name: sha256_hex(canonical_json(value)) for name, value in sorted(sections.items())}


def campaign_dependencies(spec: Mapping[str, Any], sections: Mapping[str, Any],
                          simulator_version: int = SIMULATOR_VERSION) -> dict[str, str]:
    """The ``depends`` of a campaign's record: the hash of its spec, of each of its sections and of the simulator.

    Parameters
    ----------
    spec : mapping
        The campaign's config entry (``campaigns.<name>``).
    sections : mapping
        :func:`campaign_sections` of the campaign.
    simulator_version : int
        :data:`SIMULATOR_VERSION` of the code that flew it.
    """
    return section_hashes({SPEC_SECTION: dict(spec), **sections, CODE_SECTION: {"simulator": simulator_version}})


def section_label(name: str, campaign: str) -> str:
    """How an error names a section of ``depends``: ```nmpc:` section``, ```campaigns.c:` entry``, …"""
    if name == SPEC_SECTION:
        return f"`campaigns.{campaign}:` entry"
    if name == CODE_SECTION:
        return "simulator version (towkite.sim.dependencies.SIMULATOR_VERSION)"
    return f"`{name}:` section"

"""The equality proof of a native campaign: its first runs flown again by the firmware images under QEMU give its rows.

A ``source: native`` campaign flies the firmware's C compiled for the host (:mod:`towkite.embedded.native`), so that
the certificates' tens of thousands of runs cost seconds, not hours. What it certifies is the image a chip runs only
if the two compute the same bits; :func:`prove_equality` checks that on the campaign's own draws: its first ``runs``
runs flown by the semihosting image under QEMU, and its first ``uart_runs`` by the UART image (the one a chip runs),
must give the native table's rows exactly (every column but ``solve_s``; floats by their bits). A row that differs
fails the proof, naming the first differing run, step and columns (:class:`EqualityError`); the certification stage
takes the proofs as inputs, so it stops there.

Every certificate's campaign has its own proof, on its own draws. A native campaign that is no certificate's (a
validation) stands on the proof of a certificate campaign that flies the same computation (:data:`COMPUTATION_KEYS`,
:func:`proving_campaigns`), which proves the build it flies; only without one does it get a proof of its own.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from towkite.campaign import CampaignSpec, simulate_shard
from towkite.embedded.native import first_difference

__all__ = ["LINKS", "EqualityError", "prove_equality", "proving_campaigns"]

#: The two links the proof flies, in order: the semihosting image (the campaigns' link), then the UART image.
LINKS = ("semihost", "uart")

#: What makes two native campaigns fly the same computation on runs of the same kind: the same host build (network
#: and float or Q15), control period, noise and run length. Their draws, η and run count are data, not code.
COMPUTATION_KEYS = ("controller", "model", "t_c", "noise_std", "duration")


class EqualityError(RuntimeError):
    """The native loop and a firmware image under QEMU gave different rows."""


def prove_equality(config: Mapping[str, Any], campaign: str, table: pd.DataFrame, images: Mapping[str, str | Path],
                   counts: Mapping[str, int], backoff: float | None = None) -> dict[str, Any]:
    """Fly the first runs of native ``campaign`` under QEMU on each link and compare them with ``table``'s rows.

    Parameters
    ----------
    config : mapping
        The config sections a shard of the campaign depends on, ``campaigns.<campaign>`` and the ``firmware``
        section (its HIL keys, :class:`towkite.embedded.session.HilSettings`).
    campaign : str
        A campaign with ``source: native``.
    table : pandas.DataFrame
        The campaign's merged table (rows ordered by run and time), checked against its record by the caller.
    images : mapping
        Link (:data:`LINKS`) → the firmware image of the campaign's network for that link (float, or Q15 for
        ``nnq``).
    counts : mapping
        Link → how many of the campaign's first runs to fly on it (0: none; at most the campaign's ``runs``).
    backoff : float, optional
        The verified η [m] for a campaign with ``eta: backoff``.

    Returns
    -------
    dict
        ``{"campaign", "equal": True, "runs": {link: count}, "rows": {link: rows compared}}``.

    Raises
    ------
    ValueError
        If the campaign is not native, selects its runs, or a count is negative or beyond its runs.
    EqualityError
        If a link's rows differ from the table's: the message names the link, the first differing run and step and
        the columns, and says what to do.
    """
    spec = CampaignSpec.from_config(campaign, config["campaigns"][campaign])
    key = f"the equality proof of campaign {campaign}"
    if spec.source != "native":
        raise ValueError(f"{key}: the campaign has source: {spec.source}; only a native campaign has one")
    if spec.select is not None:
        raise ValueError(f"{key}: the campaign selects its runs from {spec.select}; a proof flies runs 0, 1, …")
    for link in LINKS:
        if not 0 <= int(counts.get(link, 0)) <= spec.runs:
            raise ValueError(f"{key}: {counts.get(link)} runs on the {link} link; give 0 to {spec.runs} "
                             "(firmware.equality)")
    out: dict[str, Any] = {"campaign": campaign, "equal": True, "runs": {}, "rows": {}}
    for link in LINKS:
        count = int(counts.get(link, 0))
        out["runs"][link] = count
        if count == 0:
            out["rows"][link] = 0
            continue
        flown = {**dict(config), "firmware": {**dict(config["firmware"]), "campaign_link": link},
                 "campaigns": {campaign: {**dict(config["campaigns"][campaign]), "source": "hil", "runs": count,
                                          "shards": 1}}}
        qemu = simulate_shard(flown, campaign, 0, backoff=backoff, elf=images[link])
        native = table.loc[table["run"].to_numpy() < count].sort_values(["run", "t"], kind="stable")
        native = native.reset_index(drop=True)
        where = first_difference(native, qemu.reset_index(drop=True))
        if where is not None:
            raise EqualityError(f"{key}: the native loop and the {link} image under QEMU differ at {where}. The "
                                "native loop does not compute what the image computes, so its runs certify nothing; "
                                "find the cause (towkite.embedded.native, the host build's flags) before flying")
        out["rows"][link] = len(native)
    return out


def proving_campaigns(campaigns: Mapping[str, CampaignSpec], certificate_campaigns: Iterable[str]) -> dict[str, str]:
    """For each native campaign, the campaign whose equality proof it stands on.

    Parameters
    ----------
    campaigns : mapping
        Campaign name → its spec (every campaign of the config; the native ones are mapped).
    certificate_campaigns : iterable of str
        The campaigns the certificates fly.

    Returns
    -------
    dict
        Native campaign → itself if a certificate flies it or no native certificate campaign flies the same
        computation (:data:`COMPUTATION_KEYS`), else the first such certificate campaign (in the order given).
    """
    certificates = [c for c in certificate_campaigns if campaigns[c].source == "native"]

    def computation(name: str) -> tuple:
        return tuple(getattr(campaigns[name], key) for key in COMPUTATION_KEYS)

    out = {}
    for name, spec in campaigns.items():
        if spec.source != "native":
            continue
        same = [c for c in certificates if computation(c) == computation(name)]
        out[name] = name if name in certificates or not same else same[0]
    return out

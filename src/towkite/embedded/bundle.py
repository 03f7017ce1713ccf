"""The deployment bundle: the certified controller's C, a Makefile, an example, its README and its certificate.

``towkite-controller-<short>.tar.gz``, ``<short>`` the first :data:`SHORT_HASH_LEN` hex digits of the SHA-256 of the
deployed network's ``weights.json`` (the hash ``guarantee.json`` records as ``network_sha256``), holds one top
directory of that name with

* ``src/``: the hand-written firmware sources of :data:`BUNDLE_SOURCES` (EKF, both networks, features, step
  logic, the firmware's sin/cos/tan, the wire protocol's framing), ``gen/``: the generated sources the firmware
  was built from (EKF model and matrices, network weights and tables): both copied byte for byte;
* ``Makefile`` and ``example/main.c`` (``firmware/bundle/``), ``weights.json``, ``certificate/guarantee.json``;
* ``README.md`` (:mod:`towkite.embedded.bundle_readme`) and ``SHA256SUMS`` (``sha256sum -c`` format).

The archive is deterministic (:mod:`towkite.embedded.tarball`): the same inputs give the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from towkite.artifacts import read_json_checked, write_json_atomic
from towkite.embedded.bundle_readme import BundleFacts, bundle_readme
from towkite.embedded.tarball import write_targz

__all__ = ["BUNDLE_SOURCES", "SHORT_HASH_LEN", "BUNDLE_PREFIX", "short_hash", "bundle_name", "bundle_members",
           "network_certificates", "make_bundle"]

_log = logging.getLogger(__name__)

#: The hand-written firmware sources a bundle ships (firmware/src/). Left out, as board-specific: startup.c,
#: linker.ld, uart.c/h, link_semihost.c, semihost.c/h, regs.h, systick.c, stack.c/h and main.c (the firmware's
#: UART main loop; the bundle's example replaces it).
BUNDLE_SOURCES = ("controller.c", "controller.h", "crc16.c", "crc16.h", "ekf.c", "ekf.h", "fastmath.c", "fastmath.h",
                  "finite.h", "nn.h", "nn_f32.c", "nn_q15.c", "node.c", "node.h", "protocol.c", "protocol.h",
                  "systick.h")
#: Hex digits of the weights' SHA-256 in a bundle's name.
SHORT_HASH_LEN = 12
#: A bundle's name without its hash.
BUNDLE_PREFIX = "towkite-controller-"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def short_hash(weights: str | os.PathLike) -> str:
    """The first :data:`SHORT_HASH_LEN` hex digits of the SHA-256 of the file ``weights``."""
    return _sha256(Path(weights).read_bytes())[:SHORT_HASH_LEN]


def bundle_name(weights: str | os.PathLike) -> str:
    """``towkite-controller-<short>`` for the network ``weights`` (its weights.json)."""
    return BUNDLE_PREFIX + short_hash(weights)


def network_certificates(guarantee: Mapping[str, Any], weights_sha256: str) -> list[dict[str, Any]]:
    """The certificates of ``guarantee.json`` that flew the network whose weights.json has ``weights_sha256``."""
    return [dict(c) for c in guarantee.get("certificates") or [] if c.get("network_sha256") == weights_sha256]


def _check_image(certs: Sequence[Mapping[str, Any]], images: Mapping[str, str | os.PathLike]) -> None:
    """Refuse a firmware certificate whose recorded image is not the image built from the bundled sources."""
    for c in certs:
        if c.get("source") != "hil" or not c.get("image_sha256"):
            continue
        image = images.get(c["name"])
        if image is None:
            raise ValueError(f"certificate {c['name']!r} flew a firmware image, but the bundle was given none for it "
                             f"(given {sorted(images)}); pass the image its campaign flew (rule deploy's input)")
        digest = _sha256(Path(image).read_bytes())
        if digest != c["image_sha256"]:
            raise ValueError(f"certificate {c['name']!r} flew the image with SHA-256 {c['image_sha256']}, but {image} "
                             f"has {digest}: the firmware was rebuilt after the certificate; rerun rule `guarantee`")


def bundle_members(name: str, files: Mapping[str, str | os.PathLike], readme: str) -> dict[str, bytes]:
    """The archive members: every file of ``files`` (path in the bundle → source path) read byte for byte, the
    README, and ``SHA256SUMS`` over them all, each under the top directory ``name``."""
    content = {rel: Path(src).read_bytes() for rel, src in files.items()}
    content["README.md"] = readme.encode("utf-8")
    sums = "".join(f"{_sha256(content[rel])}  {rel}\n" for rel in sorted(content))
    content["SHA256SUMS"] = sums.encode("ascii")
    return {f"{name}/{rel}": data for rel, data in content.items()}


def make_bundle(*, out_dir: str | os.PathLike, model: str, weights: str | os.PathLike,
                sources: Sequence[str | os.PathLike], generated: Sequence[str | os.PathLike],
                makefile: str | os.PathLike, example: str | os.PathLike, guarantee: str | os.PathLike,
                size_json: str | os.PathLike, timing_json: str | os.PathLike,
                images: Mapping[str, str | os.PathLike], t_e: float, ekf: Mapping[str, Any],
                draws: Mapping[str, Sequence[float]], h_min: float) -> Path:
    """Write the bundle of ``model`` into ``out_dir``, with ``bundle.json`` beside it (rule ``deploy``).

    Parameters
    ----------
    out_dir : path
        The deploy directory (created): ``<name>.tar.gz`` and ``bundle.json`` (name, file, SHA-256s).
    model : str
        The network (config ``firmware.primary_model``).
    weights : path
        Its weights.json.
    sources : sequence of path
        The firmware's hand-written sources, exactly those of :data:`BUNDLE_SOURCES` (under ``src/``).
    generated : sequence of path
        The generated sources the firmware was built from (under ``gen/``).
    makefile, example : path
        The bundle's Makefile and example ``main.c`` (``firmware/bundle/``).
    guarantee : path
        guarantee.json (shipped byte for byte as ``certificate/guarantee.json``).
    size_json, timing_json : path
        The network's firmware ``size.json`` and ``timing.json``.
    images : mapping
        Certificate name → the firmware image its campaign flew, for every certificate with ``source: hil``.
    t_e : float
        Estimator step [s].
    ekf, draws : mapping
        The config's ``ekf`` and ``draws`` sections.
    h_min : float
        Minimum height [m].

    Returns
    -------
    pathlib.Path
        The tarball.

    Raises
    ------
    ValueError
        If ``sources`` are not :data:`BUNDLE_SOURCES`, or a firmware certificate's image is not the given one.
    """
    names = sorted(Path(s).name for s in sources)
    if names != sorted(BUNDLE_SOURCES):
        raise ValueError(f"the bundle's sources must be {sorted(BUNDLE_SOURCES)}, got {names}; rule deploy's input "
                         "`sources` lists them from towkite.embedded.bundle.BUNDLE_SOURCES")
    weights_bytes = Path(weights).read_bytes()
    weights_sha = _sha256(weights_bytes)
    name = BUNDLE_PREFIX + weights_sha[:SHORT_HASH_LEN]
    guar = read_json_checked(guarantee, "rule 'guarantee'", required=("certificates",))
    certs = network_certificates(guar, weights_sha)
    _check_image(certs, images)
    files: dict[str, str | os.PathLike] = {f"src/{Path(s).name}": s for s in sources}
    files.update({f"gen/{Path(g).name}": g for g in generated})
    files.update({"Makefile": makefile, "example/main.c": example, "weights.json": weights,
                  "certificate/guarantee.json": guarantee})
    facts = BundleFacts(name=name, model=model, weights=json.loads(weights_bytes), weights_sha256=weights_sha,
                        t_e=float(t_e), ekf=dict(ekf), draws=dict(draws), h_min=float(h_min),
                        size=read_json_checked(size_json, "rule 'firmware'", required=("flash_bytes",)),
                        timing=read_json_checked(timing_json, "rule 'firmware_timing'", required=("clock_hz",)),
                        certificates=certs)
    readme = bundle_readme(facts, [*files, "README.md", "SHA256SUMS"])
    members = bundle_members(name, files, readme)
    out_dir = Path(out_dir)
    tarball = out_dir / f"{name}.tar.gz"
    write_targz(members, tarball)
    write_json_atomic({"name": name, "file": tarball.name, "model": model, "weights_sha256": weights_sha,
                       "tarball_sha256": _sha256(tarball.read_bytes()),
                       "certificates": [c["name"] for c in certs]}, out_dir / "bundle.json")
    _log.info("wrote %s (%d files, certificates %s)", tarball, len(members), [c["name"] for c in certs])
    return tarball

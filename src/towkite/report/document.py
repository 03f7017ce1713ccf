"""The reproduction report: ``report.json`` (:mod:`towkite.report.data`) laid out by a typst template → PDF.

The template ships with the package (``templates/report.typ``, :func:`template_path`). :func:`make_report`
writes the data, copies the template beside it as the document's source, and compiles that with the
``typst`` package, its bundled fonts only. The document has no date, the data no time, and the figures are
PNGs without metadata, so the same inputs give the same PDF bytes.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from towkite.artifacts import read_json_checked, write_bytes_atomic, write_text_atomic
from towkite.embedded.firmware import image_sha256
from towkite.integrity import check_sums, sealed_json_text
from towkite.pinning import dispatch_facts
from towkite.provenance import git_info, machine_info, package_versions
from towkite.report.data import ReportContext, build_report_data
from towkite.sim.records import file_sha256

__all__ = ["MissingArtifactError", "check_inputs", "compile_pdf", "make_report", "report_provenance",
           "template_path"]

#: The name under which the template finds report.json (typst's ``sys.inputs``).
DATA_INPUT = "report-json"


class MissingArtifactError(FileNotFoundError):
    """A report input is missing; the message names what makes it."""


def template_path() -> Path:
    """The report's typst template, as shipped in the package."""
    return Path(str(resources.files("towkite.report") / "templates" / "report.typ"))


def check_inputs(inputs: Mapping[str, str], producers: Mapping[str, str]) -> None:
    """Raise :class:`MissingArtifactError` listing every missing input and what makes it; check the JSON ones.

    Parameters
    ----------
    inputs : mapping
        Input name → path.
    producers : mapping
        Input name → what makes it (a rule of the workflow, a command); an input not listed is named by its
        path only.

    Raises
    ------
    MissingArtifactError
        Every missing input, with what makes it.
    ValueError
        A JSON input that is empty, not JSON or holds NaN/inf, naming the file and what makes it.
    """
    missing = [(n, p) for n, p in inputs.items() if not os.path.exists(p)]
    if missing:
        lines = [f"  {p} (input '{n}'): made by {producers.get(n, f'the workflow (snakemake {p})')}"
                 for n, p in missing]
        raise MissingArtifactError("report: missing input(s); run what makes each:\n" + "\n".join(lines))
    for name, path in inputs.items():  # an empty, corrupt or NaN-holding JSON input is named, never half-read
        if str(path).endswith(".json"):
            maker = producers.get(name, f"the workflow (snakemake --force {path})")
            if Path(path).name == "weights.json":  # a network's: unsealed, checked against its folder's sidecar
                read_json_checked(path, maker, checksum=False)
                check_sums(path, f"rerun {maker}", required=True)
            else:
                read_json_checked(path, maker)


def report_provenance(config_sha256: str, repo_dir: str | os.PathLike, inputs: Mapping[str, str] | None = None,
                      dispatch: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Provenance of the report.

    Parameters
    ----------
    config_sha256 : str
        The config's hash.
    repo_dir : path-like
        The checkout (its git commit).
    inputs : mapping, optional
        The report's inputs: ``deployed_weights`` and ``deployed_image``, when present, are hashed.
    dispatch : mapping, optional
        The processor paths to state (default: this process's, :func:`towkite.pinning.dispatch_facts`; the
        report job logs its own, so that a replay states the job's).

    Returns
    -------
    dict
        ``git``, ``config_sha256``, ``packages``, ``machine``, ``dispatch`` (the pinned processor paths,
        :func:`towkite.pinning.dispatch_facts`) and ``deployed`` (what the certificates fly, with its SHA-256).
    """
    inputs = inputs or {}
    deployed = []
    if inputs.get("deployed_weights"):
        path = Path(inputs["deployed_weights"])
        deployed.append({"what": f"network {path.parent.name}/{path.name}", "sha256": file_sha256(path)})
    if inputs.get("deployed_image"):
        path = Path(inputs["deployed_image"])
        deployed.append({"what": f"firmware {path.parent.name}/{path.name}", "sha256": image_sha256(path)})
    return {"git": git_info(repo_dir), "config_sha256": config_sha256, "packages": package_versions(),
            "machine": machine_info(), "dispatch": dict(dispatch_facts() if dispatch is None else dispatch),
            "deployed": deployed}


def compile_pdf(typ_path: str | os.PathLike, pdf_path: str | os.PathLike, root: str | os.PathLike,
                data_path: str | os.PathLike) -> None:
    """Compile ``typ_path`` with typst's bundled fonts only (no system fonts) into ``pdf_path``, atomically.

    ``data_path`` (report.json, inside ``root``) is handed to the document as its ``sys.inputs`` entry
    :data:`DATA_INPUT`, a path from ``root``.
    """
    import typst

    rel = os.path.relpath(os.path.abspath(data_path), os.path.abspath(root)).replace(os.sep, "/")
    try:
        data = typst.compile(str(typ_path), root=str(root), ignore_system_fonts=True, font_paths=[],
                             sys_inputs={DATA_INPUT: "/" + rel})
    except typst.TypstError as exc:  # the message alone has no position: add typst's diagnostic
        raise RuntimeError(f"typst could not compile {typ_path} with {data_path}:\n"
                           f"{getattr(exc, 'diagnostic', None) or exc}") from exc
    write_bytes_atomic(data, pdf_path)


def make_report(inputs: Mapping[str, str], settings: Mapping[str, Any], ctx: ReportContext,
                provenance: Mapping[str, Any], outputs: Mapping[str, str | os.PathLike],
                root: str | os.PathLike, producers: Mapping[str, str]) -> dict[str, Any]:
    """Check the inputs, write ``report.json``, the document source and the PDF.

    Parameters
    ----------
    inputs : mapping
        Named input paths (:mod:`towkite.report.data`).
    settings, ctx, provenance
        As :func:`towkite.report.data.build_report_data` takes them.
    outputs : mapping
        ``json``, ``typ`` and ``pdf``: where report.json, the typst source (the template) and the PDF go.
    root : path-like
        The compile root: every input and output lies below it.
    producers : mapping
        What makes each input, for the message of a missing one (:func:`check_inputs`).

    Returns
    -------
    dict
        The report data written to ``outputs["json"]``.
    """
    check_inputs(inputs, producers)
    data = build_report_data(inputs, settings, ctx, provenance, root)
    write_text_atomic(sealed_json_text(data, indent=1), outputs["json"])  # with its checksum (towkite.integrity)
    write_text_atomic(template_path().read_text(encoding="utf-8"), outputs["typ"])
    compile_pdf(outputs["typ"], outputs["pdf"], root, data_path=outputs["json"])
    return data

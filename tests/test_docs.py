"""The documentation holds together (fast: reads files, runs no pipeline).

* Every key of the configs has its entry in ``config/README.md``, the configuration reference. The scheme, stated
  at the top of its ``Keys`` section: a key's entry is a heading named by its path with ``: `` between the levels
  (``#### nmpc: horizon`` for ``nmpc.horizon``, anchor ``nmpc-horizon``); a mapping whose keys are names the user
  chooses (:data:`USER_NAMED`) has one heading for its entries, ``campaigns: `<name>``` (anchor
  ``campaigns-name``), and a field of such an entry, or of a small group (:data:`FIELD_TABLES`), is a row of the
  table under its parent's heading, the field in backticks in the first cell. The keys inside
  :data:`FREE_MAPPINGS` (fatrop's options) are not config keys.
* Every link to an anchor of a Markdown file, from code, config, docs, tests and the READMEs, names a heading that
  exists in that file (GitHub's slugs).
* ``config/README.md`` stays a reference: below 500 lines.
* ``docs/measurements.md`` is a dated log: its entries are ``## YYYY-MM-DD title`` headings in non-decreasing date
  order.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from towkite.configuration import readme_anchor

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "config" / "README.md"
LOG = ROOT / "docs" / "measurements.md"
CONFIGS = [ROOT / "config" / "config.yaml", ROOT / "config" / "smoke.yaml"]
MAX_REFERENCE_LINES = 500

#: Mappings whose keys are names the user chooses: one entry for the mapping, one for its entries (``<name>``).
USER_NAMED = {("campaigns",), ("models",), ("verification", "certificates")}
#: Groups whose fields are documented as rows of the group's table, not as headings of their own (besides the
#: entries of :data:`USER_NAMED`, whose fields are table rows too).
FIELD_TABLES = {("verification", "curve"), ("verification", "runs_needed"), ("firmware", "agreement"),
                ("report", "noise"), ("report", "figure_campaigns"), ("report", "feature_comparison"),
                ("verification", "family"), ("verification", "figure_eight"), ("nmpc_solver", "tree_ip"),
                ("nmpc_solver", "fatrop"), ("nmpc_solver", "ipopt"), ("firmware", "equality")}
#: Mappings whose keys are not config keys (fatrop's own options): the mapping has its entry, its keys none.
FREE_MAPPINGS = {("nmpc_solver", "fatrop", "extra")}
NAME = "<name>"

#: Where links to Markdown anchors are looked for (relative to the repository root).
LINK_SOURCES = ["README.md", "Makefile", "Snakefile", "pyproject.toml", "config", "docs", "src", "tests",
                "workflow", "firmware", "profiles", ".ci"]
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".smk", ".c", ".h", ".typ", ".toml", ".txt", ".ld", ".sh", ""}
_LINK = re.compile(r"((?:[\w.-]+/)*[\w.-]+\.md)?#([\w-]+)")
_MD_LINK = re.compile(r"\]\((#[^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: links and markup reduced to their text, lowercase, punctuation dropped
    (``_`` and ``-`` kept), each space a ``-``."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = text.replace("`", "").replace("*", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def headings(md: str) -> list[tuple[int, str, int]]:
    """(level, text, line index) of every ATX heading outside fenced and indented code."""
    out, fenced = [], False
    for i, line in enumerate(md.splitlines()):
        if line.startswith("```"):
            fenced = not fenced
        m = re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if m and not fenced:
            out.append((len(m.group(1)), m.group(2), i))
    return out


def anchors(md: str) -> set[str]:
    """The heading anchors of a Markdown text, with GitHub's ``-1``, ``-2`` … for repeated ones."""
    seen: dict[str, int] = {}
    out = set()
    for _, text, _ in headings(md):
        s = slug(text)
        if s in seen:
            seen[s] += 1
            s = f"{s}-{seen[s]}"
        else:
            seen[s] = 0
        out.add(s)
    return out


def sections(md: str) -> dict[str, str]:
    """Anchor → the text under its heading, up to the next heading of the same or a higher level."""
    lines = md.splitlines()
    hs = headings(md)
    out = {}
    for n, (level, text, i) in enumerate(hs):
        end = next((j for lv, _, j in hs[n + 1:] if lv <= level), len(lines))
        out[slug(text)] = "\n".join(lines[i + 1:end])
    return out


def key_paths(node: Any, path: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    """Every key path of a config: user-chosen names become :data:`NAME`; the fields of a user-named entry are
    leaves (their values, such as ``eta: {uniform: …}``, are values, not keys); the mappings in a list are walked
    under the list's own path."""
    if isinstance(node, list):
        for item in node:
            yield from key_paths(item, path)
        return
    if not isinstance(node, dict) or path in FREE_MAPPINGS:
        return
    if path in USER_NAMED:
        entry = (*path, NAME)
        yield entry
        for value in node.values():
            for field in value:
                yield (*entry, str(field))
        return
    for key, value in node.items():
        yield (*path, str(key))
        yield from key_paths(value, (*path, str(key)))


def heading_of(path: tuple[str, ...]) -> str:
    return ": ".join(f"`{p}`" if p == NAME else p for p in path)


def is_table_field(path: tuple[str, ...]) -> bool:
    parent = path[:-1]
    return parent in FIELD_TABLES or (len(parent) >= 1 and parent[-1] == NAME)


def missing_entries(reference: str, paths: list[tuple[str, ...]]) -> list[str]:
    """The key paths that have no entry in the reference text (see the module docstring)."""
    have, body = anchors(reference), sections(reference)
    missing = []
    for path in paths:
        if is_table_field(path):
            rows = [line.split("|")[1] for line in body.get(slug(heading_of(path[:-1])), "").splitlines()
                    if line.startswith("|") and line.count("|") >= 3]
            if not any(f"`{path[-1]}`" in first for first in rows):
                missing.append(".".join(path))
        elif slug(heading_of(path)) not in have:
            missing.append(".".join(path))
    return missing


def config_paths() -> list[tuple[str, ...]]:
    paths: list[tuple[str, ...]] = []
    for cfg in CONFIGS:
        for p in key_paths(yaml.safe_load(cfg.read_text(encoding="utf-8"))):
            if p not in paths:
                paths.append(p)
    return paths


def source_files() -> Iterator[Path]:
    for name in LINK_SOURCES:
        top = ROOT / name
        files = [top] if top.is_file() else sorted(top.rglob("*")) if top.is_dir() else []
        for f in files:
            if f.is_file() and f.suffix in TEXT_SUFFIXES and "__pycache__" not in f.parts and f.stat().st_size < 2e6:
                yield f


def anchor_links(path: Path, text: str) -> Iterator[tuple[Path, str, int]]:
    """(target file, anchor, line number) of every ``<file>.md#<anchor>`` in a text, and in Markdown of every
    ``](#anchor)`` link to its own headings."""
    for n, line in enumerate(text.splitlines(), 1):
        for m in _LINK.finditer(line):
            target, anchor = m.group(1), m.group(2).rstrip(".:")
            if target is None:
                continue
            candidates = [ROOT / target, path.parent / target]
            found = next((c.resolve() for c in candidates if c.is_file()), candidates[0])
            yield found, anchor, n
        if path.suffix == ".md":
            for m in _MD_LINK.finditer(line):
                yield path, m.group(1)[1:], n


def broken_links(files: list[Path]) -> list[str]:
    cache: dict[Path, set[str]] = {}
    broken = []
    for f in files:
        text = f.read_text(encoding="utf-8", errors="replace")
        for target, anchor, n in anchor_links(f, text):
            if target not in cache:
                cache[target] = anchors(target.read_text(encoding="utf-8")) if target.is_file() else set()
            if anchor not in cache[target]:
                where = f.relative_to(ROOT) if f.is_relative_to(ROOT) else f
                broken.append(f"{where}:{n}: {target.name}#{anchor}")
    return broken


# ------------------------------------------------------------------------------------------------ the tests
def test_every_config_key_has_its_entry() -> None:
    missing = missing_entries(REFERENCE.read_text(encoding="utf-8"), config_paths())
    assert not missing, ("keys without an entry in config/README.md (add a heading `#### section: key`, or a row "
                         f"of its group's table): {missing}")


def test_the_configs_error_messages_name_existing_entries() -> None:
    have = anchors(REFERENCE.read_text(encoding="utf-8"))
    wrong = [".".join(p) for p in config_paths() if readme_anchor(p).split("#", 1)[1] not in have]
    assert not wrong, f"towkite.configuration.readme_anchor names no entry for {wrong}"


def test_every_markdown_anchor_link_resolves() -> None:
    broken = broken_links(list(source_files()))
    assert not broken, "links to headings that do not exist:\n" + "\n".join(broken)


def test_the_reference_is_short() -> None:
    n = len(REFERENCE.read_text(encoding="utf-8").splitlines())
    assert n < MAX_REFERENCE_LINES, f"config/README.md has {n} lines; measurements belong in docs/measurements.md"


def test_the_log_is_dated_and_in_order() -> None:
    entries = [(lv, text) for lv, text, _ in headings(LOG.read_text(encoding="utf-8")) if lv == 2]
    assert entries, "docs/measurements.md has no entries"
    dates = []
    for _, text in entries:
        m = re.match(r"^(\d{4}-\d{2}-\d{2}) \S", text)
        assert m, f"a log entry's heading starts with its date, YYYY-MM-DD, then its title: {text!r}"
        dates.append(dt.date.fromisoformat(m.group(1)))
    late = [(a, b) for a, b in zip(dates, dates[1:]) if b < a]
    assert not late, f"log entries out of date order: {late}"


# ------------------------------------------------------------------------------------------------ the checks fail
def test_a_missing_key_entry_is_found() -> None:
    text = REFERENCE.read_text(encoding="utf-8")
    paths = config_paths()
    assert missing_entries(text.replace("#### nmpc: horizon\n", "#### nmpc: horizon_gone\n"), paths) == [
        "nmpc.horizon"]
    assert missing_entries(text.replace("| `select` |", "| select |"), paths) == ["campaigns.<name>.select"]
    assert "kite.new_key" in missing_entries(text, [*paths, ("kite", "new_key")])


def test_a_wrong_anchor_is_found(tmp_path: Path) -> None:
    ref, log = "config/README.md", "docs/measurements.md"
    first_entry = slug(next(text for lv, text, _ in headings(LOG.read_text(encoding="utf-8")) if lv == 2))
    good = tmp_path / "good.py"
    good.write_text(f"# see {ref}#nmpc-horizon and {log}#{first_entry}\n")
    bad = tmp_path / "bad.py"
    bad.write_text(f"# see {ref}#nmpc-horizonx and {log}#{first_entry}x\n")
    md = tmp_path / "page.md"
    md.write_text("# Title\n\n[here](#title) and [there](#nowhere)\n")
    assert broken_links([good]) == []
    # (the expected names are split, so that this file's own links stay ones that resolve)
    assert [b.rsplit(": ", 1)[1] for b in broken_links([bad])] == ["README.md" "#nmpc-horizonx",
                                                                  "measurements.md" f"#{first_entry}x"]
    assert [b.rsplit(": ", 1)[1] for b in broken_links([md])] == ["page.md" "#nowhere"]


def test_the_slugs_are_githubs() -> None:
    assert slug("nmpc: horizon") == "nmpc-horizon"
    assert slug("campaigns: `<name>`") == "campaigns-name"
    assert slug("2026-12-22 Fresh-clone reproduction of 4a05746; the HIL certificate sized") == (
        "2026-12-22-fresh-clone-reproduction-of-4a05746-the-hil-certificate-sized")
    assert slug("IPOPT's lower minima and mu_init 0.1") == "ipopts-lower-minima-and-mu_init-01"


def test_free_mappings_are_not_walked() -> None:
    paths = list(key_paths({"nmpc_solver": {"fatrop": {"extra": {"barrier_tol_factor": 100}}}}))
    assert paths == [("nmpc_solver",), ("nmpc_solver", "fatrop"), ("nmpc_solver", "fatrop", "extra")]
    assert missing_entries(REFERENCE.read_text(encoding="utf-8"), paths) == []


@pytest.mark.parametrize("path, anchor", [
    (("nmpc", "horizon"), "nmpc-horizon"),
    (("nmpc_solver", "fatrop", "extra", "barrier_tol_factor"), "nmpc_solver-fatrop"),
    (("nmpc_solver", "tree_ip", "tol"), "nmpc_solver-tree_ip"),
    (("campaigns", "train_eta0", "runs"), "campaigns-name"),
    (("verification", "curve", "step"), "verification-curve"),
    (("verification", "runs_needed", 0, "epsilon"), "verification-runs_needed"),
    ((), "keys"),
])
def test_readme_anchor(path: tuple[Any, ...], anchor: str) -> None:
    assert readme_anchor(path) == f"config/README.md#{anchor}"

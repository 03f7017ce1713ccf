"""A small Markdown reader for config/README.md: text → blocks the report template lays out.

Blocks (dicts, one key naming the kind):

* ``{"heading": runs, "level": n}`` — level 1 is the document's first heading below the section's own;
* ``{"par": runs}`` — a paragraph;
* ``{"list": [runs, ...], "ordered": bool}`` — consecutive items of one list;
* ``{"table": {"header": [runs, ...], "rows": [[runs, ...], ...]}}`` — a pipe table;
* ``{"code": text}`` — a fenced code block.

*Runs* are inline text: a list whose items are plain strings or ``{"code": s}``, ``{"strong": s}`` or
``{"link": url, "text": s}``. The first top-level heading of the file is dropped (the report's section has its
own), and sections named in ``skip_sections`` are left out with their subsections.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

__all__ = ["inline_runs", "markdown_blocks", "runs_text"]

Runs = list[Any]

_INLINE = re.compile(r"(`[^`]+`)|(\*\*[^*]+\*\*)|(\[[^\]]+\]\([^)\s]+\))")
_HEADING = re.compile(r"^(#{1,6})\s+(.*)$")
_TABLE_RULE = re.compile(r"^\s*\|[\s:|-]+\|\s*$")
_ITEM = re.compile(r"^(\s*)([-*]|\d+\.)\s+(.*)$")


def inline_runs(text: str) -> Runs:
    """Markdown inline text → runs: `code`, **bold** and [text](url); everything else literal."""
    out: Runs = []
    pos = 0
    for m in _INLINE.finditer(text):
        if m.start() > pos:
            out.append(text[pos:m.start()])
        tok = m.group(0)
        if m.group(1):
            out.append({"code": tok[1:-1]})
        elif m.group(2):
            out.append({"strong": tok[2:-2]})
        else:
            label, url = tok[1:].split("](", 1)
            out.append({"link": url[:-1], "text": label})
        pos = m.end()
    if pos < len(text):
        out.append(text[pos:])
    return out


def runs_text(runs: Runs) -> str:
    """The plain text of runs (for tests and logs)."""
    return "".join(r if isinstance(r, str) else r.get("code", r.get("strong", r.get("text", ""))) for r in runs)


def _split_row(line: str) -> list[str]:
    body = line.strip()
    body = body[1:] if body.startswith("|") else body
    body = body[:-1] if body.endswith("|") and not body.endswith("\\|") else body
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", body)]


def markdown_blocks(md: str, skip_sections: Sequence[str]) -> list[dict[str, Any]]:
    """The blocks of a Markdown text (see the module docstring).

    Parameters
    ----------
    md : str
        The Markdown source.
    skip_sections : sequence of str
        Headings whose sections (with their subsections) are left out.
    """
    lines = md.splitlines()
    blocks: list[dict[str, Any]] = []
    para: list[str] = []
    i, skipping, skip_level, first_h1 = 0, False, 0, True

    def flush() -> None:
        if para:
            blocks.append({"par": inline_runs(" ".join(para))})
            para.clear()

    while i < len(lines):
        line = lines[i]
        heading = _HEADING.match(line)
        if heading:
            level, title = len(heading.group(1)), heading.group(2).strip()
            if skipping and level <= skip_level:
                skipping = False
            if not skipping and title in skip_sections:
                flush()
                skipping, skip_level = True, level
        if skipping:
            i += 1
            continue
        if heading:
            flush()
            if level == 1 and first_h1:
                first_h1 = False
            else:
                blocks.append({"heading": inline_runs(title), "level": level - 1})
            i += 1
        elif line.startswith("```"):
            flush()
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            blocks.append({"code": "\n".join(lines[i + 1:j])})
            i = j + 1
        elif line.strip().startswith("|") and i + 1 < len(lines) and _TABLE_RULE.match(lines[i + 1]):
            flush()
            header = _split_row(line)
            rows = []
            j = i + 2
            while j < len(lines) and lines[j].strip().startswith("|"):
                rows.append((_split_row(lines[j]) + [""] * len(header))[:len(header)])
                j += 1
            blocks.append({"table": {"header": [inline_runs(c) for c in header],
                                     "rows": [[inline_runs(c) for c in r] for r in rows]}})
            i = j
        elif _ITEM.match(line):
            flush()
            item = _ITEM.match(line)
            ordered = item.group(2) not in "-*"
            words = [item.group(3)]
            j = i + 1
            while j < len(lines) and lines[j].startswith("  ") and lines[j].strip() and not _ITEM.match(lines[j]):
                words.append(lines[j].strip())
                j += 1
            runs = inline_runs(" ".join(words))
            if blocks and "list" in blocks[-1] and blocks[-1]["ordered"] == ordered:
                blocks[-1]["list"].append(runs)
            else:
                blocks.append({"list": [runs], "ordered": ordered})
            i = j
        elif not line.strip():
            flush()
            i += 1
        else:
            para.append(line.strip())
            i += 1
    flush()
    return blocks

"""Every reference to a section of a document under docs/ names a section that exists.

The references read, in code, tests, scripts, the README and the docs themselves (a reference may
wrap over lines, also inside comments):

- a document and a quoted name: docs/design.md, "Layers" (also with a colon, single or curly
  quotes, or the word section before the name);
- a document and a bare name: docs/design.md (Hardware), or docs/design.md, Layers) at the end of
  a parenthesis;
- a document and an anchor: measurements.md#hardware (GitHub's anchor of a heading);
- a document and a section number after the section sign, which only numbered headings have;
- inside a document under docs/, its own sections: a quoted name followed by above or below, or
  see and a quoted name.

A name matches a heading of that document (any level) exactly, or without the heading's trailing
parenthesis: "Proposal sampling" names the heading "Proposal sampling (real captures)".
"""

from __future__ import annotations

import bisect
import re
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
THIS = Path(__file__).resolve()

SCANNED = ("ngpkit", "tests", "scripts", ".ci")  # folders searched, besides the files below
SCANNED_FILES = ("README.md", "pyproject.toml")
SUFFIXES = {".py", ".md", ".toml", ".cpp", ".h", ".cu", ".yml", ".yaml", ".sh", ".cfg", ".txt"}
SKIPPED_DIRS = {"__pycache__", ".venv", ".git", "build"}

_QUOTED = (r"""(?:"(?P<q1>[^"\n]{1,80})"|'(?P<q2>[^'\n]{1,80})'|\u201c(?P<q3>[^\u201d\n]{1,80})\u201d"""
           r"""|\u2018(?P<q4>[^\u2019\n]{1,80})\u2019)""")
_AFTER = (
    r"(?:\#(?P<anchor>[\w-]+)"
    r"|`?(?:\s*[,:]\s*|\s+)(?:section\s+)?" + _QUOTED +
    r"|`?\s*\((?P<paren>[A-Z][^()\",\n]*)\)"
    r"|`?,\s*(?P<bare>[A-Z][^()\",;:\n]*)\)"
    r"|`?\s*,?\s*section\s+(?P<section>[A-Z][^()\".,;:\n]*)"
    r"|`?\s*,?\s*\u00a7\s*(?P<number>\d[\d.]*))"
)
_SELF = re.compile(r"(?:\bsee\s+" + _QUOTED + r"|" + _QUOTED.replace("?P<q", "?P<s") + r"\s+(?:above|below)\b)")


def _reference_pattern(names: list[str]) -> re.Pattern:
    docs = "|".join(re.escape(n) for n in sorted(names, key=len, reverse=True))
    return re.compile(r"(?<![\w.-])(?:docs/)?(?P<doc>" + docs + r")\.md" + _AFTER)


@dataclass(frozen=True)
class Reference:
    where: str  # file:line
    doc: str  # the document's stem, e.g. "design"
    kind: str  # name, anchor or number
    target: str


def _flatten(text: str, source: bool) -> tuple[str, list[int], list[int]]:
    """The text with each line break (and, in source files, the comment marker after it) turned into
    one space, so that references wrapped over lines read as one; and the flat offsets at which
    each original line starts (for line numbers)."""
    sep = re.compile(r"[ \t]*\n[ \t]*(?:(?:#+|//+|\*)[ \t]*)?" if source else r"[ \t]*\n[ \t]*(?:>[ \t]*)?")
    out, starts, lines, pos, flat, line = [], [0], [1], 0, 0, 1
    for m in sep.finditer(text):
        out.append(text[pos:m.start()])
        flat += m.start() - pos
        out.append(" ")
        flat += 1
        line += 1
        starts.append(flat)
        lines.append(line)
        pos = m.end()
    out.append(text[pos:])
    return "".join(out), starts, lines


def _quoted(m: re.Match, prefix: str = "q") -> str | None:
    for k in range(1, 5):
        value = m.groupdict().get(f"{prefix}{k}")
        if value is not None:
            return value
    return None


def find_references(text: str, where: str, doc_names: list[str], source: bool, own_doc: str | None = None
                    ) -> list[Reference]:
    """The section references in `text` (a file's contents; `where` names it in messages). `own_doc`:
    the stem of the document `text` is, whose own sections its quoted above / below / see name."""
    flat, starts, lines = _flatten(text, source)

    def line_of(offset: int) -> str:
        return f"{where}:{lines[bisect.bisect_right(starts, offset) - 1]}"

    refs = []
    for m in _reference_pattern(doc_names).finditer(flat):
        doc = m.group("doc")
        if m.group("anchor"):
            refs.append(Reference(line_of(m.start()), doc, "anchor", m.group("anchor")))
        elif m.group("number"):
            refs.append(Reference(line_of(m.start()), doc, "number", m.group("number").rstrip(".")))
        else:
            name = _quoted(m) or m.group("paren") or m.group("bare") or m.group("section")
            refs.append(Reference(line_of(m.start()), doc, "name", name.strip()))
    if own_doc is not None:
        for m in _SELF.finditer(flat):
            name = _quoted(m) or _quoted(m, "s")
            refs.append(Reference(line_of(m.start()), own_doc, "name", name.strip()))
    return refs


@dataclass(frozen=True)
class Headings:
    names: frozenset[str]  # casefolded, whitespace collapsed, backticks removed
    anchors: frozenset[str]
    numbers: frozenset[str]


def _clean(name: str) -> str:
    return re.sub(r"\s+", " ", name.replace("`", "")).strip().casefold()


def github_anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def headings(markdown: str) -> Headings:
    names, anchors, numbers, seen = set(), set(), set(), {}
    fence = False
    for line in markdown.splitlines():
        if line.lstrip().startswith("```"):
            fence = not fence
            continue
        m = None if fence else re.match(r"#{1,6}\s+(.+?)\s*#*\s*$", line)
        if not m:
            continue
        title = m.group(1)
        names.add(_clean(title))
        names.add(_clean(re.sub(r"\s*\([^()]*\)$", "", title)))  # without a trailing parenthesis
        number = re.match(r"(\d+(?:\.\d+)*)\.?\s", title)
        if number:
            numbers.add(number.group(1))
        anchor = github_anchor(title)
        count = seen.get(anchor, 0)
        seen[anchor] = count + 1
        anchors.add(anchor if count == 0 else f"{anchor}-{count}")
    return Headings(frozenset(names), frozenset(anchors), frozenset(numbers))


def broken(refs: list[Reference], docs: dict[str, Headings]) -> list[str]:
    out = []
    for ref in refs:
        h = docs[ref.doc]
        if ref.kind == "name":
            ok = _clean(ref.target) in h.names
        elif ref.kind == "anchor":
            ok = ref.target in h.anchors
        else:
            ok = ref.target in h.numbers
        if not ok:
            out.append(f"{ref.where}: docs/{ref.doc}.md has no section {ref.kind} {ref.target!r}")
    return out


def _documents() -> dict[str, Headings]:
    return {p.stem: headings(p.read_text(encoding="utf-8")) for p in sorted(DOCS.glob("*.md"))}


def _scanned_files() -> list[Path]:
    files = [ROOT / name for name in SCANNED_FILES] + sorted(DOCS.glob("*.md"))
    for folder in SCANNED:
        for path in sorted((ROOT / folder).rglob("*")):
            if path.is_file() and path.suffix in SUFFIXES and not SKIPPED_DIRS & set(path.relative_to(ROOT).parts):
                files.append(path)
    return [p for p in files if p.exists() and p.resolve() != THIS]


def repository_references() -> list[Reference]:
    names = list(_documents())
    refs = []
    for path in _scanned_files():
        rel = path.relative_to(ROOT).as_posix()
        own = path.stem if path.parent == DOCS and path.suffix == ".md" else None
        refs += find_references(path.read_text(encoding="utf-8", errors="replace"), rel, names,
                                source=path.suffix != ".md", own_doc=own)
    return refs


def test_every_section_reference_names_a_section_that_exists():
    refs = repository_references()
    assert len(refs) >= 30, f"only {len(refs)} references found: the patterns no longer match how they are written"
    problems = broken(refs, _documents())
    assert not problems, "references to sections that do not exist:\n" + "\n".join(problems)


def test_the_design_points_to_the_measurements_it_rests_on():
    refs = [r for r in repository_references() if r.where.startswith("docs/design.md:") and r.doc == "measurements"]
    assert len(refs) >= 5


def test_a_broken_reference_is_reported():
    docs = {"design": headings("# Title\n\n## Layers\n\n### Proposal sampling (real captures)\n\n```\n# Not a heading\n```\n"),
            "measurements": headings("## Hardware\n")}
    names = list(docs)
    good = ('"""A docstring (docs/design.md, "Layers") and (design.md: \'Proposal\n    sampling\')."""\n'
            "# see docs/design.md,\n#  \"Layers\" and docs/measurements.md#hardware, design.md (Layers)\n"
            'name = "Layers only look down (docs/design.md, Layers)"\n')
    assert len(find_references(good, "good.py", names, source=True)) == 6
    assert broken(find_references(good, "good.py", names, source=True), docs) == []
    bad = ('x = 1  # docs/design.md, "Tasks"\n'
           '"""(docs/design.md, "Not a\n    heading") measurements.md#fern design.md \u00a73 design.md (Configs)"""\n')
    problems = broken(find_references(bad, "bad.py", names, source=True), docs)
    assert [p.split(": ", 1)[0] for p in problems] == ["bad.py:1", "bad.py:2", "bad.py:3", "bad.py:3", "bad.py:3"]
    own = 'As "Layers" above; see "Hardware"; "Proposal sampling" below.\n'
    problems = broken(find_references(own, "docs/design.md", names, source=False, own_doc="design"), docs)
    assert problems == ["docs/design.md:1: docs/design.md has no section name 'Hardware'"]


def test_github_anchors():
    assert github_anchor("Proposal sampling (real captures)") == "proposal-sampling-real-captures"
    assert github_anchor("Scene kinds in Instant-NGP") == "scene-kinds-in-instant-ngp"
    assert github_anchor("Methods, configs and the registry") == "methods-configs-and-the-registry"

"""Every relative link in the docs, and every ``docs/...`` mention anywhere, resolves.

Markdown links (README.md, CHANGELOG.md, docs/, benchmarks/) are checked for their file and
their ``#anchor``, with GitHub's heading slugs; a ``docs/...`` path named in any tracked file
(YAML comments, docstrings, Markdown) must be a file or folder of the repository.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = (".py", ".md", ".yaml", ".yml", ".toml", ".json5", ".txt", ".cfg", ".sh")

_FENCE = re.compile(r"^\s*(```|~~~)")
_INLINE_CODE = re.compile(r"(`+)(.+?)\1")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
_HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
_HTML_ID = re.compile(r"<a\s+(?:name|id)=\"([^\"]+)\"", re.IGNORECASE)
_DOCS_MENTION = re.compile(r"(?<![\w/.\-])docs/[A-Za-z0-9_./\-]*[A-Za-z0-9_/]")
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.\-]*:")  # http:, https:, mailto:, ...


def tracked_files(root: Path = ROOT) -> list[str]:
    """Files under version control (every file when this is not a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "ls-files"], cwd=root, capture_output=True, text=True, timeout=60, check=True
        ).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        out = []
    files = [f for f in out if f and (root / f).is_file()]
    if not files:
        files = [
            str(p.relative_to(root))
            for p in root.rglob("*")
            if p.is_file() and ".git" not in p.parts
        ]
    return sorted(files)


def doc_files(files: list[str]) -> list[str]:
    """The Markdown files whose links are checked."""
    return [
        f
        for f in files
        if f.endswith(".md")
        and (f in ("README.md", "CHANGELOG.md") or f.startswith(("docs/", "benchmarks/")))
    ]


def _prose_lines(text: str):
    """(line number, line) for the lines outside fenced code blocks."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield n, line


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text (before de-duplication)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links -> their text
    text = text.replace("`", "").replace("*", "")
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = "".join(c for c in text if c.isalnum() or c in " -_")
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor a Markdown file offers: heading slugs (with GitHub's -1, -2 suffixes for
    repeated headings) and explicit ``<a name=...>`` / ``<a id=...>``."""
    seen: dict[str, int] = {}
    out: set[str] = set()
    text = path.read_text(encoding="utf-8", errors="replace")
    for _, line in _prose_lines(text):
        out.update(_HTML_ID.findall(line))
        m = _HEADING.match(line)
        if not m:
            continue
        s = slug(m.group(2))
        if s in seen:
            seen[s] += 1
            out.add(f"{s}-{seen[s]}")
        else:
            seen[s] = 0
            out.add(s)
    return out


def dead_links(root: Path, md_files: list[str]) -> list[str]:
    """``file:line: target (why)`` for every relative link that does not resolve."""
    bad = []
    cache: dict[Path, set[str]] = {}
    for rel in md_files:
        src = root / rel
        text = src.read_text(encoding="utf-8", errors="replace")
        for n, line in _prose_lines(text):
            prose = _INLINE_CODE.sub("", line)
            targets = _LINK.findall(prose)
            m = _REF_DEF.match(prose)
            if m:
                targets.append(m.group(1))
            for target in targets:
                if _EXTERNAL.match(target):
                    continue
                path_part, _, anchor = target.partition("#")
                dest = (src.parent / path_part).resolve() if path_part else src.resolve()
                try:
                    dest.relative_to(root.resolve())
                except ValueError:
                    bad.append(f"{rel}:{n}: {target} (outside the repository)")
                    continue
                if not dest.exists():
                    bad.append(f"{rel}:{n}: {target} (no such file)")
                    continue
                if anchor and dest.suffix == ".md":
                    if dest not in cache:
                        cache[dest] = anchors(dest)
                    if anchor.lower() not in cache[dest]:
                        bad.append(f"{rel}:{n}: {target} (no heading with anchor #{anchor})")
    return bad


def dead_docs_mentions(root: Path, files: list[str]) -> list[str]:
    """``file:line: docs/...`` for every mention of a docs/ path that is not in the repository."""
    bad = []
    for rel in files:
        if not rel.endswith(TEXT_SUFFIXES) and Path(rel).name != "run":
            continue
        try:
            text = (root / rel).read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
        for n, line in enumerate(text.splitlines(), 1):
            for m in _DOCS_MENTION.finditer(line):
                mention = m.group(0).rstrip("/")
                if not (root / mention).exists():
                    bad.append(f"{rel}:{n}: {mention}")
    return bad


def test_every_relative_markdown_link_resolves():
    md = doc_files(tracked_files())
    assert "README.md" in md and any(f.startswith("docs/") for f in md)
    assert not dead_links(ROOT, md), "\n".join(dead_links(ROOT, md))


def test_every_docs_mention_names_a_file_of_the_repository():
    # this file's own examples of dead paths are written on purpose
    files = [f for f in tracked_files() if f != "tests/test_docs_links.py"]
    bad = dead_docs_mentions(ROOT, files)
    assert not bad, "\n".join(bad)


def test_github_slugs():
    assert slug("3.3 Solver rounds over Zenoh") == "33-solver-rounds-over-zenoh"
    assert (
        slug("Sampled-data effects and `safety.margin`") == "sampled-data-effects-and-safetymargin"
    )
    assert (
        slug("Certification (dual, admm; on by default, `--no-certify` to study the raw iterate)")
        == "certification-dual-admm-on-by-default---no-certify-to-study-the-raw-iterate"
    )
    assert slug("`consensus`: Tan and Dimarogonas, the thesis's composite method") == (
        "consensus-tan-and-dimarogonas-the-thesiss-composite-method"
    )


@pytest.fixture
def tree(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text(
        "# Title\n\n## The mixer\n\n## Repeated\n\n## Repeated\n\n```\n[in code](gone.md)\n```\n"
        "Inline `[code](gone.md)` is not a link. [out](https://example.org/x.md)\n"
    )
    (tmp_path / "README.md").write_text(
        "[a](docs/a.md) [m](docs/a.md#the-mixer) [r](docs/a.md#repeated-1) [self](#top)\n"
        '<a name="top"></a>\n'
    )
    return tmp_path


def test_a_good_tree_passes(tree):
    assert dead_links(tree, ["README.md", "docs/a.md"]) == []
    assert dead_docs_mentions(tree, ["README.md", "docs/a.md"]) == []


def test_a_dead_file_link_fails(tree):
    (tree / "docs" / "b.md").write_text("see [x](missing.md) and [y](../docs/a.md)\n")
    bad = dead_links(tree, ["docs/b.md"])
    assert (
        len(bad) == 1 and "missing.md (no such file)" in bad[0] and bad[0].startswith("docs/b.md:1")
    )


def test_a_dead_anchor_fails(tree):
    (tree / "CHANGELOG.md").write_text(
        "[x](docs/a.md#no-such-section)\n[y](docs/a.md#repeated-2)\n"
    )
    bad = dead_links(tree, ["CHANGELOG.md"])
    assert len(bad) == 2 and all("no heading with anchor" in b for b in bad)


def test_a_link_out_of_the_repository_fails(tree):
    (tree / "docs" / "c.md").write_text("[x](../../elsewhere.md)\n")
    assert "outside the repository" in dead_links(tree, ["docs/c.md"])[0]


def test_a_dead_docs_mention_in_a_comment_or_docstring_fails(tree):
    gone = "docs/" + "nowhere.md"
    (tree / "s.yaml").write_text(f"# the rows: {gone}, section 2\nname: x\n")
    (tree / "m.py").write_text(f'"""See {gone}."""\n\n# and docs/a.md is fine\n')
    bad = dead_docs_mentions(tree, ["s.yaml", "m.py"])
    assert bad == [f"s.yaml:1: {gone}", f"m.py:1: {gone}"]

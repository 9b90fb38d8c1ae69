"""Every relative link of README.md and docs/*.md (text and image links, `[t](x.md#anchor)`,
`[t](#anchor)`, reference definitions) names a file that exists, and a `#anchor` into a Markdown
file names one of its headings by GitHub's slug (lowercase, spaces to '-', punctuation but '-'
and '_' dropped, '-1', '-2', ... after repeats). http(s) and mailto links are not followed;
links inside code (fenced blocks, `spans`) are not links."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest
from conftest import ROOT

EXTERNAL = ("http://", "https://", "mailto:")
FENCE = re.compile(r"^ {0,3}(```|~~~).*?^ {0,3}\1[^\n]*$", re.S | re.M)
CODE_SPAN = re.compile(r"(`+)(?!`).+?(?<!`)\1(?!`)", re.S)
# [text](target "title") and ![alt](target), the text allowing one level of nested brackets
INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*(<[^>]*>|[^\s)]+)(?:\s+[\"'(][^)]*)?\)")
DEFINITION = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)", re.M)
HEADING = re.compile(r"^ {0,3}#{1,6}[ \t]+(.*?)(?:[ \t]+#+)?[ \t]*$", re.M)


def markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def without_code(text: str) -> str:
    """`text` with fenced code blocks and code spans blanked (line numbers kept)."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return CODE_SPAN.sub(lambda m: "\n" * m.group(0).count("\n"), text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: links reduced to their text, markup and punctuation other
    than '-' and '_' dropped, lowercase, each space a '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = re.sub(r"<[^>]+>", "", text)
    return re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors of a Markdown file's headings, repeats numbered as GitHub numbers them."""
    seen: dict[str, int] = {}
    out = set()
    for m in HEADING.finditer(FENCE.sub("", path.read_text())):
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(text: str) -> list[tuple[int, str]]:
    """(line, target) of every link and reference definition outside code."""
    text = without_code(text)
    found = [(m.start(), m.group(1)) for m in INLINE.finditer(text)]
    found += [(m.start(), m.group(1)) for m in DEFINITION.finditer(text)]
    return [(text.count("\n", 0, at) + 1, target.strip("<>")) for at, target in sorted(found)]


def broken_links(path: Path) -> list[str]:
    """One line per link of `path` that does not resolve: a missing file or a missing heading."""
    out = []
    for line, target in links(path.read_text()):
        if target.lower().startswith(EXTERNAL):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / unquote(file_part)).resolve() if file_part else path
        where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{line}"
        if not dest.exists():
            out.append(f"{where}: ({target}): no file {dest}")
        elif anchor and dest.suffix.lower() == ".md" and unquote(anchor) not in anchors(dest):
            out.append(f"{where}: ({target}): {dest.name} has no heading with anchor "
                       f"#{anchor} (it has: {', '.join(sorted(anchors(dest)))})")
    return out


@pytest.mark.parametrize("path", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve_to_a_file_and_a_heading(path):
    broken = broken_links(path)
    assert not broken, "\n".join(broken)


def test_the_checker_finds_a_missing_file_a_missing_heading_and_skips_code(tmp_path):
    (tmp_path / "other.md").write_text("# Other page: `x.y`\n\n## Same\n\n## Same\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n"
        "[ok](other.md) [ok](other.md#other-page-xy) [ok](other.md#same-1) ![img](other.md)\n"
        "[ok](#page) [web](https://example.com/none.md) [mail](mailto:a@b.c)\n"
        "`[in code](gone.md)`\n\n```\n[in a block](gone.md)\n```\n"
        "[gone](gone.md) ![gone](img/gone.png) [bad](other.md#nope) [bad](#nope)\n"
        "[ref]: missing/ref.md\n")
    found = broken_links(page)
    assert [line.split(": ", 2)[1] for line in found] == [
        "(gone.md)", "(img/gone.png)", "(other.md#nope)", "(#nope)", "(missing/ref.md)"], found
    assert slug("Simulating your own part: `experiments.simulate`") == (
        "simulating-your-own-part-experimentssimulate")
    assert slug("What is refused, in one line naming the file and the item") == (
        "what-is-refused-in-one-line-naming-the-file-and-the-item")

"""The docs hold together: every relative link and anchor in docs/*.md and README.md resolves,
pictures exist and stay small, and the API and CLI pages cover every public name and option."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import graphite_features as gf
from graphite_bench import cli as bench_cli
from graphite_features import cli, viz
from graphite_train import cli as train_cli

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md")) + sorted((DOCS / "models").glob("*.md")) + [ROOT / "README.md"]
REQUIRED = ("index.md", "quickstart.md", "how_it_works.md", "api.md", "choosing_parameters.md", "cli.md")
MAX_IMAGE_BYTES = 300 * 1024

_FENCE = re.compile(r"^\s*(```|~~~)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_INLINE_CODE = re.compile(r"(`+)(.+?)\1")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
_REFERENCE = re.compile(r"^\s*\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$")
_HTML = re.compile(r"""<(?:a|img)\b[^>]*?\b(?:href|src)\s*=\s*["']([^"']+)["']""", re.I)
_HTML_ANCHOR = re.compile(r"""<a\b[^>]*?\b(?:id|name)\s*=\s*["']([^"']+)["']""", re.I)
_SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def prose_lines(text: str):
    """(line number, line) outside fenced code blocks."""
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield number, line


def slugify(heading: str) -> str:
    """GitHub's anchor for a heading: markup dropped, lower case, punctuation removed, spaces -> '-'."""
    text = _INLINE_CODE.sub(lambda m: m.group(2), heading)
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)  # links and images keep their text
    text = re.sub(r"<[^>]+>", "", text)  # inline HTML
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)  # keeps letters, digits, '_', '-', spaces
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor a page defines: heading slugs (with GitHub's -1, -2 for repeats) and HTML ids."""
    seen: dict[str, int] = {}
    found: set[str] = set()
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        found.update(_HTML_ANCHOR.findall(line))
        m = _HEADING.match(line)
        if m:
            slug = slugify(m.group(2))
            count = seen.get(slug, 0)
            seen[slug] = count + 1
            found.add(slug if count == 0 else f"{slug}-{count}")
    return found


def links(path: Path):
    """(line number, target) of every link and image in a page, code excluded."""
    for number, line in prose_lines(path.read_text(encoding="utf-8")):
        line = _INLINE_CODE.sub("code", line)
        for pattern in (_LINK, _REFERENCE, _HTML):
            for target in pattern.findall(line):
                yield number, target


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """Human-readable list of the relative links of ``path`` that do not resolve."""
    problems = []
    for number, target in links(path):
        if not target or _SCHEME.match(target) or target.startswith("//"):
            continue  # external links are not checked here
        file_part, _, anchor = target.partition("#")
        dest = path if not file_part else (path.parent / file_part).resolve()
        where = f"{path.relative_to(root)}:{number}: {target}"
        if not dest.exists():
            problems.append(f"{where}: {file_part} does not exist")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{where}: no heading with anchor #{anchor} in {dest.name}")
    return problems


# --- the checker itself ---------------------------------------------------------------------

@pytest.mark.parametrize("heading, slug", [
    ("Quickstart", "quickstart"),
    ("`GraphiteExtractor`", "graphiteextractor"),
    ("`__version__`", "__version__"),
    ("Visualisation: `graphite_features.viz`", "visualisation-graphite_featuresviz"),
    ("Scans: the 3DMatch convention", "scans-the-3dmatch-convention"),
    ("Patch radius, patch size and seeds", "patch-radius-patch-size-and-seeds"),
    ("`graphite dump-config`", "graphite-dump-config"),
    ("Scores and `min_score`", "scores-and-min_score"),
])
def test_slugify_follows_github(heading, slug):
    assert slugify(heading) == slug


def test_checker_finds_broken_links_and_anchors(tmp_path):
    (tmp_path / "other.md").write_text("# Real heading\n\n## Twice\n\n## Twice\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n"
        "[ok](other.md#real-heading) [ok2](other.md#twice-1) [self](#page) [web](https://example.com/x)\n"
        "[missing](nothere.md) [bad anchor](other.md#nope) ![img](img.png) [selfbad](#nowhere)\n"
        "`[code](ignored.md)`\n\n```\n[fenced](ignored.md)\n```\n")
    problems = broken_links(page, root=tmp_path)
    assert len(problems) == 4, problems
    assert any("nothere.md does not exist" in p for p in problems)
    assert any("#nope" in p for p in problems) and any("#nowhere" in p for p in problems)
    assert any("img.png does not exist" in p for p in problems)


# --- the real pages ---------------------------------------------------------------------------

def test_required_pages_exist():
    missing = [name for name in REQUIRED + ("models.md", "benchmarks.md") if not (DOCS / name).is_file()]
    assert not missing, f"missing docs pages: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_anchor_resolves(page):
    problems = broken_links(page)
    assert not problems, "\n".join(problems)


def test_index_links_every_page():
    targets = {t.partition("#")[0] for _, t in links(DOCS / "index.md")}
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")} - {"index.md"}
    assert pages <= targets, sorted(pages - targets)


def test_pictures_exist_are_small_and_are_used():
    images = sorted((DOCS / "images").glob("*.png"))
    assert {p.name for p in images} >= {"registration_before_after.png", "keypoints_by_score.png",
                                        "descriptor_colors.png"}
    used = {(page.parent / t).resolve() for page in PAGES for _, t in links(page) if t.endswith(".png")}
    for image in images:
        assert image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", image
        assert image.stat().st_size < MAX_IMAGE_BYTES, f"{image.name}: {image.stat().st_size} bytes"
        assert image.resolve() in used, f"{image.name} is not referenced by any page"


def test_api_page_covers_every_public_name():
    headings = {m.group(2) for _, line in prose_lines((DOCS / "api.md").read_text()) if (m := _HEADING.match(line))}
    names = set(gf.__all__) | set(viz.__all__)
    missing = sorted(n for n in names if not any(f"`{n}`" in h for h in headings))
    assert not missing, f"docs/api.md has no heading for {missing}"


def test_cli_page_covers_every_command_and_option():
    text = (DOCS / "cli.md").read_text()
    parser = cli.build_parser()
    for command in parser.commands:
        assert f"## `graphite {command}`" in text, command
    subparsers = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    commands = dict(subparsers.choices)
    commands.update(train=train_cli.build_parser(), bench=bench_cli.build_parser())  # delegated to the dev packages
    for command, sub in commands.items():
        for action in sub._actions + parser._actions:
            for option in action.option_strings:
                assert re.search(rf"`{re.escape(option)}[` ]", text), f"docs/cli.md lacks {command} {option}"


def test_how_it_works_draws_the_network():
    text = (DOCS / "how_it_works.md").read_text()
    assert "```mermaid" in text
    for layer in ("TAG 6 → 8, K = 1", "TAG 8 → 16, K = 2", "TAG 16 → 32, K = 3", "TAG 32 → 16, K = 3",
                  "TAG 16 → 8, K = 2", "TAG 8 → 1, K = 1", "scatter-max", "L2 normalisation", "sigmoid"):
        assert layer in text, layer

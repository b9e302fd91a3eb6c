"""The documentation a newcomer reads holds: a short README, links that lead somewhere, and only
`make` targets and `pipeline` commands that exist."""

from __future__ import annotations

import argparse
import re
import unicodedata
from pathlib import Path

import pytest

from pipeline.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
MAX_README_LINES = 300

FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.DOTALL)
# [text](target) and ![alt](target); the target ends at whitespace (an optional "title" follows)
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})[ \t]+(.+?)[ \t]*#*[ \t]*$", re.MULTILINE)
# a command starts a line or a code span, or follows `$ `, `;`, `&&`, `|`, `(` and variables (`CI=1`)
START = r"(?:^|[;&|(]|\$ )[ \t]*(?:\w+=\S*[ \t]+)*"
MAKE = re.compile(START + r"make((?:[ \t]+[^\s`'\"|;&)]+)+)", re.MULTILINE)
PIPELINE = re.compile(START + r"(?:\S*python\S*[ \t]+-m[ \t]+|\S*/)?pipeline((?:[ \t]+[^\s`'\"|;&)]+)+)",
                      re.MULTILINE)


def _prose(text: str) -> str:
    """The text outside fenced code blocks (where links and headings live)."""
    return FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)


def _quoted(text: str) -> list[str]:
    """Every piece of code the page quotes: fenced blocks (line by line) and code spans."""
    pieces = [line for block in FENCE.finditer(text) for line in block.group(0).splitlines()[1:-1]]
    pieces += [span.group(2) for span in CODE_SPAN.finditer(_prose(text))]
    return pieces


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: markup dropped, lower case, punctuation removed (letters,
    digits, `-`, `_` and spaces kept), spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)   # a link keeps its text
    text = text.replace("`", "").replace("*", "")
    text = unicodedata.normalize("NFC", text).lower()
    text = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN")
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    anchors = set()
    for match in HEADING.finditer(_prose(page.read_text())):
        slug = _slug(match.group(2))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def _make_targets() -> set[str]:
    targets = set()
    for line in (ROOT / "Makefile").read_text().splitlines():
        match = re.match(r"^([^\s:=#][^:=]*?):(?!=)", line)
        if match:
            targets.update(match.group(1).split())
    return targets - {".PHONY"}


def _commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _id(page: Path) -> str:
    return str(page.relative_to(ROOT))


def test_the_readme_is_read_in_five_minutes() -> None:
    lines = README.read_text().count("\n")
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines: move detail into docs/"


def test_the_checks_see_what_they_check() -> None:
    """The extractors find the links, commands and headings they are meant to (so that the
    tests below cannot pass by finding nothing)."""
    page = ("# A `b` (c)\n\nSee [x](docs/a.md#a-b-c) and ![i](i.png).\n\n"
            "```sh\nmake run   # then\n.venv/bin/pipeline study run sessions/ --out out/\n```\n"
            "Or `pipeline query --tables`, `make test`, `pipeline/cli.py`, `python -m pipeline --help`,\n"
            "`ruff check pipeline tests`, `CI=1 make bench`.\n")
    assert [m.group(1) for m in LINK.finditer(_prose(page))] == ["docs/a.md#a-b-c", "i.png"]
    assert _slug("A `b` (c)") == "a-b-c"
    assert _slug("The method, as implemented (`pipeline/transfer/`)") == \
        "the-method-as-implemented-pipelinetransfer"
    quoted = _quoted(page)
    assert [m.group(1).split()[0] for q in quoted for m in MAKE.finditer(q)] == ["run", "test", "bench"]
    assert [m.group(1).split()[:2] for q in quoted for m in PIPELINE.finditer(q)] == \
        [["study", "run"], ["query", "--tables"], ["--help"]]
    assert {"run", "test", "bench"} <= _make_targets()
    assert {"run", "study", "query"} <= set(_commands(build_parser()))


def _broken_links(page: Path) -> list[str]:
    broken = []
    for match in LINK.finditer(_prose(page.read_text())):
        target = match.group(1)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):   # https:, mailto: ...: not ours to check
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target}: no file {file}")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            broken.append(f"{target}: no heading with the anchor #{anchor} in {file}")
    return broken


def _missing_make_targets(text: str, targets: set[str]) -> list[str]:
    missing = []
    for piece in _quoted(text):
        for match in MAKE.finditer(piece):
            for word in match.group(1).split():
                if word.startswith("#"):
                    break
                if word.startswith("-") or "=" in word:   # options and variables
                    continue
                if word not in targets:
                    missing.append(f"make {word}")
                break   # the first target is the one the text means
    return missing


def _missing_commands(text: str, commands: dict[str, argparse.ArgumentParser]) -> list[str]:
    missing = []
    for piece in _quoted(text):
        for match in PIPELINE.finditer(piece):
            words = match.group(1).split()
            name = words[0]
            if not re.fullmatch(r"[a-z][a-z-]*", name):   # an option, a placeholder (COMMAND), `...`
                continue
            if name not in commands:
                missing.append(f"pipeline {name}")
                continue
            subcommands = _commands(commands[name])
            if subcommands and len(words) > 1 and re.fullmatch(r"[a-z][a-z-]*", words[1]) \
                    and words[1] not in subcommands:
                missing.append(f"pipeline {name} {words[1]}")
    return missing


def test_the_checks_catch_a_mistake(tmp_path: Path) -> None:
    (tmp_path / "other.md").write_text("# Other page\n\n## Its part\n")
    page = tmp_path / "page.md"
    page.write_text("# Here\n\n[ok](other.md#its-part), [ok](#here), [gone](missing.md), "
                    "[bad anchor](other.md#no-such-part), [web](https://example.org/x.md).\n\n"
                    "```sh\nmake run\nmake nothing-like-this\n.venv/bin/pipeline study run s/ --out o/\n"
                    "pipeline study rerun s/\npipeline frobnicate\n```\n")
    assert [b.split(":")[0] for b in _broken_links(page)] == ["missing.md", "other.md#no-such-part"]
    assert _missing_make_targets(page.read_text(), _make_targets()) == ["make nothing-like-this"]
    assert _missing_commands(page.read_text(), _commands(build_parser())) == \
        ["pipeline study rerun", "pipeline frobnicate"]


@pytest.mark.parametrize("page", PAGES, ids=_id)
def test_every_relative_link_resolves(page: Path) -> None:
    broken = _broken_links(page)
    assert not broken, f"{_id(page)}: " + "; ".join(broken)


@pytest.mark.parametrize("page", PAGES, ids=_id)
def test_every_quoted_make_target_exists(page: Path) -> None:
    missing = _missing_make_targets(page.read_text(), _make_targets())
    assert not missing, f"{_id(page)} quotes targets the Makefile does not have: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=_id)
def test_every_quoted_pipeline_command_exists(page: Path) -> None:
    missing = _missing_commands(page.read_text(), _commands(build_parser()))
    assert not missing, f"{_id(page)} quotes commands the CLI does not have: {missing}"

"""The sample `pipeline query` outputs of docs/tables.md are what the command prints: each
documented query over the published study (`--out out/study-2022`) is run on the suite's own
reproduction of it, on a 100-column terminal, and its printed table compared line by line."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "tables.md"
STUDY_OUT = "out/study-2022"  # where the page's `make reproduce` writes


def documented_queries(text: str, out: str) -> list[tuple[list[str], list[str]]]:
    """(argv after `pipeline`, printed lines) of each `$ .venv/bin/pipeline query ... --out OUT`
    line of the page that is followed by its printed table (rich's, which starts with ┏)."""
    lines, found = text.splitlines(), []
    for i, line in enumerate(lines):
        if not line.startswith("$ .venv/bin/pipeline query "):
            continue
        argv = shlex.split(line[2:])[1:]
        if "--out" not in argv or argv[argv.index("--out") + 1] != out:
            continue
        printed = []
        for following in lines[i + 1:]:
            if following.startswith(("$", "```")):
                break
            printed.append(following)
        if printed[:1] and printed[0].startswith("┏"):
            found.append((argv, printed))
    return found


def printed_on_a_terminal(argv: list[str]) -> list[str]:
    env = {**os.environ, "TTY_COMPATIBLE": "1", "NO_COLOR": "1", "COLUMNS": "100"}  # rich: a terminal
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", *argv], env=env, capture_output=True,
                          text=True, check=True)
    return [line.rstrip() for line in re.sub(r"\x1b\[[0-9;]*m", "", done.stdout).rstrip("\n").splitlines()]


def test_the_page_has_published_study_samples() -> None:
    # the check below must see what it checks: two queries with their tables
    assert len(documented_queries(PAGE.read_text(), STUDY_OUT)) == 2


def test_the_published_study_samples_are_what_the_command_prints(published_results) -> None:
    for argv, documented in documented_queries(PAGE.read_text(), STUDY_OUT):
        argv[argv.index("--out") + 1] = str(published_results.out)
        assert printed_on_a_terminal(argv) == documented, argv[1]


def test_a_stale_sample_is_caught(published_results) -> None:
    argv, documented = documented_queries(PAGE.read_text(), STUDY_OUT)[0]
    argv[argv.index("--out") + 1] = str(published_results.out)
    stale = [line.replace("0.87 ", "0.88 ") for line in documented]
    assert stale != documented and printed_on_a_terminal(argv) != stale


@pytest.mark.parametrize("text, expected", [
    ("$ .venv/bin/pipeline query \"select 1\" --out out/study-2022\n┏━┓\n$ x\n", 1),
    ("$ .venv/bin/pipeline query \"select 1\" --out out\n┏━┓\n```\n", 0),   # another folder
    ("$ .venv/bin/pipeline query \"select 1\" --out out/study-2022\n```\n", 0),  # nothing printed
    ("$ .venv/bin/pipeline query \"select 1\" --out out/study-2022\nerror: x\n```\n", 0),  # an error
])
def test_the_parser_finds_only_samples_of_the_published_study(text, expected) -> None:
    assert len(documented_queries(text, STUDY_OUT)) == expected

"""The command line behaves like the tools people already use: --version, python -m, -q/-v on
every command, every option's default and examples in every help, and a help that is fast
because it imports none of the heavy libraries."""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys

import pytest

import pipeline
from pipeline.cli_parser import build_parser, version
from tests.helpers import ROOT


def _leaves(parser: argparse.ArgumentParser, words: tuple[str, ...] = ()):
    """(words, parser) of every command that runs something (`study reproduce`, `run`, ...)."""
    groups = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not groups:
        yield words, parser
        return
    for name, sub in groups[0].choices.items():
        yield from _leaves(sub, (*words, name))


COMMANDS = [words for words, _ in _leaves(build_parser())]


def test_every_command_is_listed() -> None:
    expected = {("init",), ("study", "reproduce"), ("study", "run"), ("study", "status"), ("study", "design"),
                ("simulate", "study"), ("simulate", "session"), ("ingest",), ("detect",), ("segment",),
                ("run",), ("review",), ("query",), ("calibrate",), ("correct",)}
    assert set(COMMANDS) == expected and len(COMMANDS) == len(expected)


@pytest.mark.parametrize("words", COMMANDS, ids=" ".join)
def test_every_help_shows_the_defaults_and_ends_with_examples(
        words: tuple[str, ...], capsys: pytest.CaptureFixture[str]) -> None:
    parser = dict(_leaves(build_parser()))[words]
    for action in parser._actions:
        if action.option_strings and not any(action.default is x for x in (None, False, argparse.SUPPRESS)):
            shown = parser.formatter_class(parser.prog)._get_help_string(action) % {
                "default": action.default, "prog": parser.prog}
            assert "default" in shown, f"{words} {action.option_strings}: help shows no default"
    with pytest.raises(SystemExit) as stopped:
        build_parser().parse_args([*words, "--help"])
    assert stopped.value.code == 0
    help_text = capsys.readouterr().out
    examples = help_text.rstrip().split("\nexamples:\n")[-1].splitlines()
    assert 1 <= len(examples) <= 2 and all(
        f"{line} ".startswith(f"  pipeline {' '.join(words)} ") for line in examples), help_text
    # and the examples parse
    for line in examples:
        build_parser().parse_args(shlex.split(line)[1:])


@pytest.mark.parametrize("words", COMMANDS, ids=" ".join)
def test_quiet_and_verbose_on_every_command(words: tuple[str, ...]) -> None:
    example = shlex.split(dict(_leaves(build_parser()))[words].epilog.splitlines()[1])[1:]
    assert build_parser().parse_args([*example, "-q"]).quiet is True
    assert build_parser().parse_args([*example, "--verbose"]).verbose is True
    assert build_parser().parse_args(["-v", *example]).verbose is True
    assert build_parser().parse_args(example).quiet is False


def test_seed_and_trials_say_their_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["study", "reproduce", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # unwrapped
    assert "random-weight trials (default: 100)" in text
    assert "seed of the random-weight baseline (default: 0)" in text


def test_version_names_the_commit_in_a_checkout() -> None:
    done = subprocess.run([sys.executable, "-m", "pipeline", "--version"], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    assert done.stdout.strip() == version()
    assert done.stdout.startswith(f"pipeline {pipeline.__version__} (git {head}")


HEAVY = ("numpy", "pandas", "scipy", "pyarrow", "rich", "cv2", "av", "dask", "rerun", "duckdb",
         "jsonschema", "matplotlib")

IMPORTED = """
import sys
from pipeline.cli_parser import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(" ".join(sorted({m.split(".")[0] for m in sys.modules})))
"""


def test_the_stages_load_without_scipy_signal() -> None:
    """scipy.signal (0.9 s to import: a third of an up-to-date `pipeline ingest`) only once a
    recording is segmented."""
    script = ("import sys; from pipeline.jobs.make import stage_of; "
              "[stage_of(name) for name in ('ingest', 'detect', 'segment', 'transfer', 'review')]; "
              "import pipeline.segment; print('scipy.signal' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                          check=True)
    assert done.stdout.split() == ["False"]


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["run", "--help"],
                                  ["study", "reproduce", "--help"], ["run"]], ids=" ".join)
def test_help_imports_no_heavy_library(argv: list[str]) -> None:
    done = subprocess.run([sys.executable, "-c", IMPORTED, *argv], cwd=ROOT, capture_output=True, text=True,
                          check=True)
    modules = set(done.stdout.split()[-1000:])
    assert not modules & set(HEAVY), sorted(modules & set(HEAVY))

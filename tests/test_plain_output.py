"""Output that is not a terminal: tables as tab-separated rows (or Markdown), lines never wrapped,
and text that looks like rich markup (`[adaptive]`, `[red]`, `[/]`) printed as it is."""

from __future__ import annotations

from types import SimpleNamespace

import pandas as pd
import pytest
from rich.table import Table

from pipeline import cli_output as cli
from pipeline.jobs import Outcome, SessionRun

MARKUP = "[adaptive] [red]x[/] [/]"
LONG = "a-very-long-word-that-a-terminal-would-wrap " * 4


@pytest.fixture(autouse=True)
def _plain(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cli.console, "soft_wrap", True)  # as `dispatch` sets it for a pipe
    monkeypatch.setattr(cli, "table_format", "auto")


def _table() -> Table:
    table = Table(title=f"title {MARKUP}", caption="2 rows")
    table.add_column("method")
    table.add_column("mean accuracy", justify="right")
    table.add_row(MARKUP, "-0.0015479")
    table.add_row(LONG, "0.5\tand\nmore")
    return table


def test_a_table_prints_as_tab_separated_rows_when_not_a_terminal(capsys: pytest.CaptureFixture[str]) -> None:
    cli.print_table(_table())
    assert capsys.readouterr().out.splitlines() == [
        f"title {MARKUP}", "method\tmean accuracy", f"{MARKUP}\t-0.0015479",
        f"{LONG}\t0.5 and more", "2 rows"]


def test_format_md_prints_markdown(monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(cli, "table_format", "md")
    table = _table()
    table.add_row("a|b", "1")
    cli.print_table(table)
    assert capsys.readouterr().out.splitlines() == [
        f"**title {MARKUP}**", "", "| method | mean accuracy |", "| --- | --- |",
        f"| {MARKUP} | -0.0015479 |", f"| {LONG} | 0.5 and more |", "| a\\|b | 1 |", "2 rows"]


def test_format_is_an_option_of_the_commands_that_print_tables() -> None:
    from pipeline.cli_parser import build_parser

    for argv in (["study", "reproduce", "--data", "d", "--out", "o"], ["study", "run", "s"],
                 ["study", "status", "o"], ["run", "s"], ["query", "--tables"]):
        assert build_parser().parse_args([*argv, "--format", "md"]).format == "md"
        assert build_parser().parse_args(argv).format == "auto"


def test_results_keep_markup_like_text_and_whole_rows(capsys: pytest.CaptureFixture[str]) -> None:
    summary = pd.DataFrame({"method": ["[adaptive]", "random_actions"], "n_participants": [19, 19],
                            "mean_accuracy": [0.5, -0.0015479], "se_timesteps": [0.01, 0.02],
                            "se_participants": [0.03, 0.04]})
    tests = pd.DataFrame({"method": ["[red]paper[/]"], "baseline": ["[/]random_weights"], "df": [18],
                          "t": [2.5], "p": [0.02]})
    cli.print_results(summary, tests, 17)
    lines = capsys.readouterr().out.splitlines()
    assert "[adaptive]\t0.500\t0.010\t0.030" in lines
    assert "random actions\t-0.002\t0.020\t0.040" in lines  # the label whole, the number whole
    assert "[red]paper[/] vs [/]random weights: t(18) = 2.50, p = 0.020" in lines


def test_messages_print_user_and_table_text_as_it_is(capsys: pytest.CaptureFixture[str]) -> None:
    session = SimpleNamespace(participant="P01")
    outcome = Outcome(None, "P01", "canonical", "ingest", "failed", detail=f"{MARKUP} {LONG}")
    cli.print_outcomes(session, [outcome])  # type: ignore[arg-type]
    assert capsys.readouterr().out == f"✗ ingest P01 canonical: failed ({MARKUP} {LONG})\n"

    run = SessionRun(session=session, notes=[MARKUP], stopped=f"study.toml: {MARKUP}")  # type: ignore[arg-type]
    cli.print_run(None, run)  # type: ignore[arg-type]
    assert capsys.readouterr().out == f"{MARKUP}\nstopped: study.toml: {MARKUP}\n"

    cli.print_note(f"{MARKUP} {LONG}")
    assert capsys.readouterr().out == f"note: {MARKUP} {LONG}\n"

    progress = cli.study_progress()
    display = cli.StudyDisplay(progress)
    from pipeline.jobs import StudyProgress

    record = Outcome("P01", "P01 [red]canonical[/]", "canonical", "ingest", "failed",
                        error=f"error: {MARKUP}")
    display.update(StudyProgress(total=1, stages={"ingest": [0, 1]}), record)
    assert capsys.readouterr().out == f"✗ ingest P01 [red]canonical[/] canonical: failed ({MARKUP})\n"

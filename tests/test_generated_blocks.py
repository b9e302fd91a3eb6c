"""`make bench` and `make accuracy` write their figures into docs/performance.md themselves:
each rewrites only its own block, from a run that finished whole, and refuses a page whose
markers are missing or duplicated. No benchmark or rendering runs here: fake modules and
fake scores stand in for them."""

from __future__ import annotations

import os
import re
import sys
import types
from pathlib import Path

import pandas as pd
import pytest

from bench import run as bench_run
from pipeline import accuracy as evaluate
from pipeline.io import doc_blocks
from pipeline.model.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "performance.md"
RUN = doc_blocks.RunInfo("2026-12-20 18:02–18:09 UTC",
                         "2 cores, AMD EPYC, load average 1.50 1.20 0.90 at start", "make bench")

PROSE_BEFORE = "# Perf\n\nHand-written, with ünïcode and trailing spaces   \n\n"
PROSE_AFTER = "\n\nMore prose.\r\nA CRLF line, a `<!-- begin: other -->` in a code span.\n"


def page_with(body: str, name: str = "make bench") -> str:
    return (PROSE_BEFORE + doc_blocks.begin_marker(name) + "\n" + body
            + doc_blocks.end_marker(name) + PROSE_AFTER)


def test_replacing_a_block_keeps_every_byte_outside_it(tmp_path: Path) -> None:
    page = tmp_path / "performance.md"
    page.write_bytes(page_with("old figures\n| a | b |\n").encode())
    doc_blocks.write_block(page, "make bench", "new figures\n")
    data = page.read_bytes()
    before = (PROSE_BEFORE + "<!-- begin: make bench -->\n").encode()
    after = ("<!-- end: make bench -->" + PROSE_AFTER).encode()
    assert data == before + b"new figures\n" + after
    doc_blocks.write_block(page, "make bench", "new figures\n")   # the same run again: no drift
    assert page.read_bytes() == before + b"new figures\n" + after


def test_a_block_is_found_by_its_own_name_only() -> None:
    text = page_with("bench\n") + page_with("accuracy\n", "make accuracy")
    replaced = doc_blocks.replace_block(text, "make accuracy", "new\n")
    assert replaced == page_with("bench\n") + page_with("new\n", "make accuracy")


@pytest.mark.parametrize(("text", "message"), [
    (PROSE_BEFORE + PROSE_AFTER, r"no line `<!-- begin: make bench -->`"),
    (PROSE_BEFORE + "<!-- begin: make bench -->\nx\n" + PROSE_AFTER, r"no line `<!-- end: make bench -->`"),
    (page_with("x\n") + page_with("y\n"), r"lines 5, 15: `<!-- begin: make bench -->` appears 2 times"),
    (page_with("x\n<!-- end: make bench -->\n"), r"`<!-- end: make bench -->` appears 2 times"),
    (PROSE_BEFORE + "<!-- end: make bench -->\nx\n<!-- begin: make bench -->\n",
     r"line 5: `<!-- end: make bench -->` comes before `<!-- begin: make bench -->`"),
    # a marker inside a line is prose, not a marker
    (PROSE_BEFORE + "see <!-- begin: make bench --> and <!-- end: make bench -->\n", r"no line"),
], ids=["no markers", "no end", "two blocks", "two ends", "end first", "inline markers"])
def test_a_page_without_its_markers_once_is_refused(tmp_path: Path, text: str, message: str) -> None:
    page = tmp_path / "performance.md"
    page.write_bytes(text.encode())
    with pytest.raises(InputError, match=message) as caught:
        doc_blocks.write_block(page, "make bench", "figures\n")
    assert str(caught.value).startswith(f"{page}: ") and "\n" not in str(caught.value)
    assert page.read_bytes() == text.encode()


FAKE_ROWS = [
    {"name": "naive loop", "value": 62.04, "unit": "ms"},
    {"name": "fast | path", "value": 0.19318, "unit": "ms", "baseline": "naive loop", "ratio": 321.15,
     "target": "<= 1 ms"},
    {"name": "frames", "value": 1979.6, "unit": "frames/s", "baseline": None, "ratio": None, "target": ""},
]

FAKE_SECTION = """### fake

- date: 2026-12-20 18:02–18:09 UTC
- machine: 2 cores, AMD EPYC, load average 1.50 1.20 0.90 at start
- command: `make bench`

| benchmark | value | unit | target | ratio | baseline |
|---|---|---|---|---|---|
| naive loop | 62 | ms |  |  |  |
| fast \\| path | 0.193 | ms | <= 1 ms | 321× | naive loop |
| frames | 1,980 | frames/s |  |  |  |"""


def test_a_fake_bench_result_renders_to_the_expected_table() -> None:
    section = bench_run.Section("fake", RUN, FAKE_ROWS)
    assert bench_run.render_section(section) == FAKE_SECTION
    assert bench_run.render_block([section]) == bench_run.NOTE + "\n\n" + FAKE_SECTION + "\n"


def test_a_rendered_block_reads_back_as_its_figures() -> None:
    body = bench_run.render_block([bench_run.Section("fake", RUN, FAKE_ROWS)])
    (section,) = bench_run.parse_block(body)
    assert section.module == "fake" and section.run == RUN
    assert [r["name"] for r in section.rows] == ["naive loop", "fast | path", "frames"]
    assert [r["value"] for r in section.rows] == [62, 0.193, 1980]
    assert [r["ratio"] for r in section.rows] == [None, 321, None]
    assert bench_run.render_block([section]) == body


def test_a_hand_edited_block_is_refused() -> None:
    body = bench_run.render_block([bench_run.Section("fake", RUN, FAKE_ROWS)])
    for edited, message in [(body.replace("| 62 |", "| about 62 |"), "not a number"),
                            (body.replace("- date: 2026-12-20 18:02–18:09 UTC", "- date: yesterday"),
                             "is not `YYYY-MM-DD"),
                            (body.replace("| baseline |", "| note |"), "columns"),
                            (body.replace(bench_run.NOTE, "Figures:"), "generated note")]:
        with pytest.raises(InputError, match=message):
            bench_run.parse_block(edited)


def test_the_committed_page_holds_both_blocks_in_the_generated_format() -> None:
    text = PAGE.read_text()
    body = doc_blocks.block(text, bench_run.BLOCK, page=PAGE)
    sections = bench_run.parse_block(body, page=PAGE)
    assert bench_run.render_block(sections) == body   # exactly what a run would have written
    modules = [bench_run.short_name(m) for m in bench_run.MODULES]
    assert [s.module for s in sections] == [m for m in modules if m in {s.module for s in sections}]
    assert all(s.rows for s in sections)
    accuracy = doc_blocks.block(text, evaluate.BLOCK, page=PAGE)
    run, summary = evaluate.parse_accuracy_block(accuracy, page=PAGE)
    assert evaluate.accuracy_block(summary, run) == accuracy
    # the profiles of the run that wrote it (`real` joined after the last whole run)
    assert set(summary.profile) <= set(evaluate.PROFILES) and len(summary.profile) >= 2


def test_the_run_records_the_machine_and_the_command(monkeypatch: pytest.MonkeyPatch) -> None:
    machine = doc_blocks.machine()
    assert doc_blocks.MACHINE.match(machine)
    assert machine.startswith(f"{os.cpu_count()} cores, {doc_blocks.cpu_model()}, load average ")
    model = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.MULTILINE)
    if model:
        assert doc_blocks.cpu_model() == " ".join(model.group(1).split())
    monkeypatch.delenv("MAKELEVEL", raising=False)
    monkeypatch.delenv("STUDY_DATA", raising=False)
    monkeypatch.setenv("BENCH_STUDY_SIZE", "1280x720")
    assert doc_blocks.command_line(["python", "bench/run.py"], ["detect"], settings=bench_run.SETTINGS) == \
        "BENCH_STUDY_SIZE=1280x720 python bench/run.py detect"
    monkeypatch.setenv("MAKELEVEL", "1")
    assert doc_blocks.command_line(["python", "bench/run.py"], [], make_target="bench",
                                   settings=bench_run.SETTINGS) == "BENCH_STUDY_SIZE=1280x720 make bench"
    from datetime import UTC, datetime
    assert doc_blocks.date_range(datetime(2026, 12, 20, 23, 50, tzinfo=UTC),
                                 datetime(2026, 12, 21, 0, 10, tzinfo=UTC)) == \
        "2026-12-20 23:50–2026-12-21 00:10 UTC"


# ---- bench/run.py as a whole, on fake modules

def fake_module(monkeypatch: pytest.MonkeyPatch, name: str, rows: list[dict] | Exception) -> list[int]:
    """A benchmark module `bench.bench_NAME` whose run() returns `rows` (or raises them)."""
    calls: list[int] = []

    def run() -> list[dict]:
        calls.append(1)
        if isinstance(rows, Exception):
            raise rows
        return rows

    module = types.ModuleType(f"bench.bench_{name}")
    module.run = run  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, module.__name__, module)
    return calls


@pytest.fixture
def bench_page(tmp_path: Path) -> Path:
    """A page whose block holds an earlier run of `kept` and of `fast`."""
    page = tmp_path / "performance.md"
    earlier = [bench_run.Section("kept", RUN, [{"name": "kept row", "value": 1.0, "unit": "s"}]),
               bench_run.Section("fast", RUN, [{"name": "old fast row", "value": 9.0, "unit": "s"}])]
    page.write_text(page_with(bench_run.render_block(earlier)))
    return page


def test_bench_writes_its_sections_and_keeps_the_others(monkeypatch, bench_page: Path) -> None:
    monkeypatch.setattr(bench_run, "MODULES", ["bench.bench_kept", "bench.bench_fast"])
    fake_module(monkeypatch, "fast", FAKE_ROWS)
    monkeypatch.delenv("MAKELEVEL", raising=False)
    assert bench_run.main(["fast", "--page", str(bench_page)], modules=["bench.bench_fast"]) == 0
    text = bench_page.read_text()
    assert text.startswith(PROSE_BEFORE + "<!-- begin: make bench -->\n")
    assert text.endswith("<!-- end: make bench -->" + PROSE_AFTER.replace("\r\n", "\n"))
    kept, fast = bench_run.parse_block(doc_blocks.block(text, "make bench"))
    assert (kept.module, kept.rows[0]["name"], kept.run) == ("kept", "kept row", RUN)
    assert fast.module == "fast" and [r["name"] for r in fast.rows] == [r["name"] for r in FAKE_ROWS]
    assert fast.run.command == f"python bench/run.py fast --page {bench_page}"
    assert doc_blocks.DATE.match(fast.run.date) and doc_blocks.MACHINE.match(fast.run.machine)


def test_a_failed_bench_run_leaves_the_page_as_it_was(monkeypatch, bench_page: Path) -> None:
    before = bench_page.read_bytes()
    fake_module(monkeypatch, "fast", FAKE_ROWS)
    fake_module(monkeypatch, "broken", RuntimeError("the benchmark broke"))
    with pytest.raises(RuntimeError, match="the benchmark broke"):
        bench_run.main(["--page", str(bench_page)], modules=["bench.bench_fast", "bench.bench_broken"])
    assert bench_page.read_bytes() == before
    # a module that cannot be imported is skipped: a partial run, not written either
    assert bench_run.main(["--page", str(bench_page)],
                          modules=["bench.bench_fast", "bench.bench_absent"]) == 0
    assert bench_page.read_bytes() == before
    assert bench_run.main(["--no-write", "--page", str(bench_page)], modules=["bench.bench_fast"]) == 0
    assert bench_page.read_bytes() == before


def test_bench_refuses_a_page_without_its_block_before_running(monkeypatch, tmp_path: Path, capsys) -> None:
    page = tmp_path / "performance.md"
    page.write_text(PROSE_BEFORE)
    calls = fake_module(monkeypatch, "fast", FAKE_ROWS)
    assert bench_run.main(["--page", str(page)], modules=["bench.bench_fast"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {page}: no line `<!-- begin: make bench -->`: the generated block needs its " \
                  "begin and end markers, each on a line of its own\n"
    assert calls == [] and page.read_text() == PROSE_BEFORE


# ---- make accuracy, with fake scores in place of rendering

SUMMARY = pd.DataFrame([
    {"profile": "default", "recordings": 4, "exact sequences": 4, "steps right (edit distance)": 1.0,
     "wrong steps": 0, "wrong and unflagged": 0, "max t_end error (s)": 0.3912},
    {"profile": "hard", "recordings": 4, "exact sequences": 3, "steps right (edit distance)": 0.9871,
     "wrong steps": 2, "wrong and unflagged": 1, "max t_end error (s)": 4.756},
])


def test_a_fake_accuracy_summary_renders_to_the_expected_table() -> None:
    run = doc_blocks.RunInfo(RUN.date, RUN.machine, "make accuracy")
    assert evaluate.accuracy_block(SUMMARY, run) == """\
- date: 2026-12-20 18:02–18:09 UTC
- machine: 2 cores, AMD EPYC, load average 1.50 1.20 0.90 at start
- command: `make accuracy`

| profile | recordings | exact sequences | steps right (edit distance) | wrong steps | wrong and unflagged \
| max t_end error (s) |
|---|---|---|---|---|---|---|
| `default` | 4 | 4 | 100 % | 0 | 0 | 0.39 |
| `hard` | 4 | 3 | 98.7 % | 2 | 1 | 4.76 |
"""


@pytest.fixture
def fake_evaluation(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str]]:
    """Two published participants, scored without rendering (P02 of `hard` crashes when the
    list holds "crash"); records what was evaluated."""
    evaluated: list[tuple[str, str]] = []
    monkeypatch.setattr(evaluate, "published_sequences",
                        lambda study, data: {"P01": {"canonical": (0, 1)}, "P02": {"canonical": (1, 0)}})

    def score(study, data_dir, participant, *, sequences, work, profile, **_):
        evaluated.append((profile, participant))
        if ("crash", "") in evaluated and (profile, participant) == ("hard", "P02"):
            raise RuntimeError("detection crashed")
        return [evaluate.RecordingScore(participant, "canonical", profile, 2, True, 0, (), (), 0.25)], work

    monkeypatch.setattr(evaluate, "evaluate_participant", score)
    monkeypatch.delenv("MAKELEVEL", raising=False)
    return evaluated


def test_a_whole_accuracy_run_writes_its_block(fake_evaluation, tmp_path: Path) -> None:
    page = tmp_path / "performance.md"
    page.write_text(page_with("old\n", "make accuracy"))
    # one worker: the fake records its calls in this process (forked workers' would stay there)
    assert evaluate.main(["--data", str(tmp_path), "--page", str(page), "--workers", "1"]) == 0
    assert len(fake_evaluation) == 2 * len(evaluate.PROFILES)  # 2 participants, every profile
    text = page.read_text()
    run, summary = evaluate.parse_accuracy_block(doc_blocks.block(text, "make accuracy"))
    assert run.command == f"python -m pipeline.accuracy --data {tmp_path} --page {page} --workers 1"
    assert summary.to_dict("records") == [
        {"profile": p, "recordings": 2, "exact sequences": 2, "steps right (edit distance)": 1.0,
         "wrong steps": 0, "wrong and unflagged": 0, "max t_end error (s)": 0.25}
        for p in evaluate.PROFILES]
    assert text.startswith(PROSE_BEFORE) and text.endswith(PROSE_AFTER.replace("\r\n", "\n"))


def test_a_partial_or_failed_accuracy_run_leaves_the_page(fake_evaluation, tmp_path: Path, capsys) -> None:
    page = tmp_path / "performance.md"
    page.write_text(page_with("old\n", "make accuracy"))
    before = page.read_bytes()
    for partial in (["--participants", "P01"], ["--profiles", "hard"], ["--no-write"]):
        assert evaluate.main(["--data", str(tmp_path), "--page", str(page), "--workers", "1", *partial]) == 0
        assert page.read_bytes() == before
    assert "not written: a run of some participants or profiles" in capsys.readouterr().out
    fake_evaluation.append(("crash", ""))
    with pytest.raises(RuntimeError, match="detection crashed"):   # the whole run's last recording
        evaluate.main(["--data", str(tmp_path), "--page", str(page), "--workers", "1"])
    assert fake_evaluation[-1] == ("hard", "P02") and page.read_bytes() == before


def test_accuracy_refuses_a_page_without_its_block_before_rendering(fake_evaluation, tmp_path: Path,
                                                                    capsys) -> None:
    page = tmp_path / "performance.md"
    page.write_text(page_with("bench only\n"))
    assert evaluate.main(["--data", str(tmp_path), "--page", str(page)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {page}: no line `<!-- begin: make accuracy -->`")
    assert fake_evaluation == []

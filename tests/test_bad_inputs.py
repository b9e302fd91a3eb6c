"""The bad-input matrix: one table of cases across every input.

Each case damages one input of a small, known-good world (a synthetic study in the
published layout, an annotated session, a session with two tiny videos, an ingested
MCAP, a session with detections), runs one command in-process through
`pipeline.cli.main` and checks what a user is promised:

- the exit code (2 bad input; 1 a recording failed and the others went on; 0 salvaged);
- the one line saying what is wrong: `error: FILE: WHERE: WHAT` alone on stderr for exit 2,
  else the failed recording's line in what was printed;
- no traceback;
- every file that was there before is byte-identical afterwards, and no file or folder
  is left that the case does not expect (no partial output, no temporary file).
"""

from __future__ import annotations

import csv
import errno
import hashlib
import json
import os
import re
import shutil
import socket
import sys
import threading
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np
import pandas as pd
import pytest
import tomli_w

from pipeline import cli
from pipeline.cli import main
from pipeline.ingest import ingest_recording
from pipeline.io.mcap_rewrite import rewrite_mcap
from pipeline.model.study import load_study
from pipeline.simulate.study import simulate_study
from tests.builders import canonical_script
from tests.helpers import ROOT
from tests.video_fixtures import pattern, stamps, truncate, write_mkv, write_video

STUDY_TOML = ROOT / "sessions" / "study.toml"

# ------------------------------------------------------------------ the world every case starts from

MANIFEST_ANN = ('participant = "P01"\nquestionnaire = "../../data/survey_data.csv"\n'
                '[recordings.canonical]\ndemonstration = "canonical.csv"\n'
                '[recordings.actual]\ndemonstration = "actual.csv"\n')
MANIFEST_VID = ('participant = "P01"\n[recordings.canonical]\nvideo = "canonical.mp4"\n'
                '[recordings.actual]\nvideo = "actual.mp4"\n')
MANIFEST_ONE = 'participant = "P01"\n[recordings.canonical]\nvideo = "canonical.mp4"\n'


def _audio_only(path: Path) -> Path:
    with av.open(str(path), "w", format="mp4") as out:
        stream = out.add_stream("aac", rate=16_000)
        for i in range(12):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp",
                                               layout="mono")
            frame.sample_rate, frame.pts = 16_000, i * 1024
            out.mux(stream.encode(frame))
        out.mux(stream.encode(None))
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Built once; every case works on its own copy."""
    root = tmp_path_factory.mktemp("world")
    shutil.copy(STUDY_TOML, root / "study.toml")
    study = load_study(STUDY_TOML)
    people = simulate_study(study, root / "data", 3, seed=2)
    ann = root / "ann" / "P01"
    ann.mkdir(parents=True)
    for task in ("canonical", "actual"):
        rows = "".join(f"{k + 1},{a}\n" for k, a in enumerate(people[0].sequences[task]))
        (ann / f"{task}.csv").write_text("step,action\n" + rows)
    (ann / "session.toml").write_text(MANIFEST_ANN)

    sources = root / "sources"
    sources.mkdir()
    write_video(sources / "good.mp4", frames=15)
    write_video(sources / "fast.mp4", frames=30, container_options={"movflags": "faststart"})
    write_video(sources / "long.mp4", frames=90)  # ~0.9 MB: 64 KB in its middle hit real frames
    _audio_only(sources / "audio.mp4")
    write_video(sources / "mpeg4.avi", codec="mpeg4", frames=8)

    vid = root / "vid" / "P01"
    vid.mkdir(parents=True)
    for task in ("canonical", "actual"):
        shutil.copy(sources / "good.mp4", vid / f"{task}.mp4")
    (vid / "session.toml").write_text(MANIFEST_VID)

    later = root / "later" / "P01"
    later.mkdir(parents=True)
    shutil.copy(sources / "good.mp4", later / "canonical.mp4")
    (later / "session.toml").write_text(MANIFEST_ONE)
    ingest_recording(later / "canonical.mp4", root / "later" / "out" / "P01" / "canonical.mcap",
                     participant="P01", task="canonical")

    seg = root / "seg" / "P01"
    seg.mkdir(parents=True)
    shutil.copy(sources / "good.mp4", seg / "canonical.mp4")
    (seg / "session.toml").write_text(MANIFEST_ONE)
    (root / "seg" / "out" / "P01").mkdir(parents=True)
    canonical_script()[0].detections().to_parquet(
        root / "seg" / "out" / "P01" / "canonical.detections.parquet")
    (root / "notes.txt").write_text("a user's notes, not the pipeline's\n")
    return root


# ------------------------------------------------------------------ editing the world


def edit_csv(relative: str, change: Callable[[list[list[str]]], None]) -> Callable[[Path], None]:
    def setup(root: Path) -> None:
        path = root / relative
        with path.open(newline="", encoding="utf-8-sig") as handle:
            rows = list(csv.reader(handle))
        change(rows)
        with path.open("w", newline="") as handle:
            csv.writer(handle).writerows(rows)
    return setup


SURVEY = "data/survey_data.csv"


def survey_cell(line: int, column: str, value: str) -> Callable[[Path], None]:
    """Set `column` of the survey's file line `line` (4 = the first participant, P01)."""
    def change(rows: list[list[str]]) -> None:
        rows[line - 1][rows[0].index(column)] = value
    return edit_csv(SURVEY, change)


def survey_drop(column: str) -> Callable[[Path], None]:
    def change(rows: list[list[str]]) -> None:
        k = rows[0].index(column)
        for row in rows:
            del row[k]
    return edit_csv(SURVEY, change)


def survey_duplicate_after_q1(rows: list[list[str]]) -> None:
    """A second export tag Q7_1 right after Q1 (column 18): every later column shifts."""
    k = rows[0].index("Q1") + 1
    for n, row in enumerate(rows):
        row.insert(k, ["Q7_1", "Explain", '{"ImportId":"x"}'][n] if n < 3 else "2")


def survey_rename(renames: dict[str, str]) -> Callable[[Path], None]:
    """A re-export whose column ids changed."""
    def change(rows: list[list[str]]) -> None:
        rows[0] = [renames.get(name, name) for name in rows[0]]
    return edit_csv(SURVEY, change)


def survey_as_codes(line: int = 0, column: str = "", code: str = "") -> Callable[[Path], None]:
    """The survey in Qualtrics' numeric-codes form ("values"), through the study file's codes;
    then `column` of file line `line` set to `code`."""
    answers = {a.column: a for a in load_study(STUDY_TOML).questionnaire.answers if a.kind == "choice"}

    def change(rows: list[list[str]]) -> None:
        for k, name in enumerate(rows[0]):
            for row in rows[3:] if name in answers else ():
                if row[k]:
                    row[k] = str(answers[name].codes[answers[name].choices.index(row[k])])
        if line:
            rows[line - 1][rows[0].index(column)] = code
    return edit_csv(SURVEY, change)


def study_answer(index: int, **changes: object) -> Callable[[Path], None]:
    """`[[questionnaire.answers]]` item `index` of the world's study.toml changed (None: key removed)."""
    def setup(root: Path) -> None:
        path = root / "study.toml"
        document = tomllib.loads(path.read_text())
        item = document["questionnaire"]["answers"][index]
        for key, value in changes.items():
            if value is None:
                item.pop(key, None)
            else:
                item[key] = value
        path.write_text(tomli_w.dumps(document))
    return setup


def survey_as(encoding: str, line: int, column: str, value: str,
              delimiter: str = ",") -> Callable[[Path], None]:
    """The survey written in another encoding or with another separator, one cell changed."""
    def setup(root: Path) -> None:
        path = root / SURVEY
        with path.open(newline="", encoding="utf-8-sig") as handle:
            rows = list(csv.reader(handle))
        rows[line - 1][rows[0].index(column)] = value
        with path.open("w", newline="", encoding=encoding) as handle:
            csv.writer(handle, delimiter=delimiter).writerows(rows)
    return setup


def nested_toml(relative: str, key: str, depth: int, *, arrays: bool) -> Callable[[Path], None]:
    """`key` set to a value `depth` levels deep: arrays (`[[[…]]]`) or dotted tables."""
    def setup(root: Path) -> None:
        path = root / relative
        text = path.read_text()
        value = "[" * depth + "]" * depth if arrays else "1"
        name = key if arrays else ".".join([key] + ["a"] * depth)
        path.write_text(f"{name} = {value}\n" + text)  # first: a top-level key
    return setup


def mcap_u64(relative: str, field: str, value: int) -> Callable[[Path], None]:
    """Overwrite one little-endian u64 of an MCAP: the header record's length (after the 8-byte
    magic and its opcode) or the footer's summary start (the footer is the last record)."""
    def setup(root: Path) -> None:
        path = root / relative
        data = bytearray(path.read_bytes())
        at = {"header-length": 9, "summary-start": len(data) - 8 - 20}[field]
        data[at:at + 8] = value.to_bytes(8, "little")
        path.write_bytes(bytes(data))
    return setup


def segmented(root: Path) -> None:
    """The `seg` session segmented (without corrections), as `pipeline correct` needs it."""
    from pipeline.jobs import segment_session
    from pipeline.model.session import load_session

    study = load_study(root / "study.toml")
    segment_session(study, load_session(root / "seg" / "P01", study), root / "seg" / "out")


def write(relative: str, content: str | bytes) -> Callable[[Path], None]:
    def setup(root: Path) -> None:
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
    return setup


def replace(relative: str, old: str, new: str) -> Callable[[Path], None]:
    def setup(root: Path) -> None:
        path = root / relative
        text = path.read_text()
        assert old in text, (relative, old)
        path.write_text(text.replace(old, new, 1))
    return setup


def delete(relative: str) -> Callable[[Path], None]:
    return lambda root: (root / relative).unlink()


def copy(source: str, target: str) -> Callable[[Path], None]:
    return lambda root: shutil.copy(root / source, root / target)


def steps(*setups: Callable[[Path], None]) -> Callable[[Path], None]:
    def setup(root: Path) -> None:
        for one in setups:
            one(root)
    return setup


def random_bytes(size: int = 4096, seed: int = 5) -> bytes:
    return np.random.default_rng(seed).bytes(size)


def corrupt_middle(source: str, target: str, size: int = 64 * 1024) -> Callable[[Path], None]:
    def setup(root: Path) -> None:
        data = bytearray((root / source).read_bytes())
        middle = len(data) // 2
        data[middle: middle + size] = np.random.default_rng(3).bytes(size)
        (root / target).write_bytes(bytes(data))
    return setup


def cut(relative: str, fraction: float = 0.5) -> Callable[[Path], None]:
    return lambda root: truncate(root / relative, root / relative, fraction)


def escaping_task_key(root: Path) -> None:
    path = root / "study.toml"
    document = tomllib.loads(path.read_text())
    document["tasks"]["../../ESCAPED"] = document["tasks"].pop("canonical")
    document["rig"]["tasks"]["../../ESCAPED"] = document["rig"]["tasks"].pop("canonical")
    document["canonical_task"] = "../../ESCAPED"
    path.write_text(tomli_w.dumps(document))


def fifo(relative: str) -> Callable[[Path], None]:
    """Replace `relative` with a FIFO. A reader that opens it would block forever: a watchdog
    polls for one (opening the write end succeeds only while a reader has it open) and lets it
    go with an empty read, so that a regression fails the case instead of hanging the suite."""
    def setup(root: Path) -> None:
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.unlink(missing_ok=True)
        os.mkfifo(path)
        threading.Thread(target=_release_readers, args=(path,), daemon=True).start()
    return setup


def _release_readers(path: Path, polls: int = 600) -> None:
    for _ in range(polls):  # about a minute (a case takes a second), then the thread ends
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        except OSError as exc:
            if exc.errno != errno.ENXIO:  # ENXIO: nobody reading; anything else: the FIFO is gone
                return
        threading.Event().wait(0.1)


def unix_socket(relative: str) -> Callable[[Path], None]:
    def setup(root: Path) -> None:
        path = root / relative
        path.unlink(missing_ok=True)
        with socket.socket(socket.AF_UNIX) as server:
            server.bind(str(path))  # the socket file stays after the socket is closed
    return setup


def image_folder(relative: str, numbers: list[int] | range, fps: int = 25) -> Callable[[Path], None]:
    """Numbered images `frame0000.png`... at `relative` (a session's folder), named in its manifest."""
    def setup(root: Path) -> None:
        folder = root / relative
        folder.mkdir(parents=True)
        for n in numbers:
            bgr = cv2.cvtColor(pattern(n, noise=8), cv2.COLOR_RGB2BGR)
            cv2.imwrite(str(folder / f"frame{n:04d}.png"), bgr)
        manifest = folder.parent / "session.toml"
        manifest.write_text(manifest.read_text().replace('video = "canonical.mp4"',
                                                         f'video = "{folder.name}"\nfps = {fps}', 1))
    return setup


def mkv_with_stamps(relative: str, shift_ms: dict[int, int]) -> Callable[[Path], None]:
    """A Matroska file whose packets carry shifted stamps (frame: ms), named in the manifest."""
    def setup(root: Path) -> None:
        path = root / relative
        write_mkv(path, stamps(shift_ms))
        manifest = path.parent / "session.toml"
        manifest.write_text(manifest.read_text().replace('"canonical.mp4"', f'"{path.name}"', 1))
    return setup


def drop_video_channel(root: Path) -> None:
    rewrite_mcap(root / "later/out/P01/canonical.mcap", replace_topics=["/overhead/video"])


def symlink(relative: str, target: str) -> Callable[[Path], None]:
    def setup(root: Path) -> None:
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).symlink_to(root / target, target_is_directory=(root / target).is_dir())
    return setup


def query_tables(root: Path) -> None:
    """A folder `pipeline query` reads: one study table at its top level."""
    (root / "q").mkdir()
    pd.DataFrame({"participant": ["P01", "P02"], "accuracy": [0.5, 0.75]}).to_parquet(
        root / "q" / "summary.parquet")


def stdout_is_a_terminal(root: Path) -> None:
    """Standard output (the test's capture of it, replaced after every test) says it is a tty."""
    sys.stdout.isatty = lambda: True  # type: ignore[method-assign]


def pipeline_table(path: Path, stage: str) -> bytes:
    """A Parquet file carrying the pipeline's provenance, as `stage` would have written it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    record = {"package": "assembly-pipeline", "version": "1", "stage": stage, "inputs": {}}
    pq.write_table(pa.table({"participant": ["P01"]}).replace_schema_metadata(
        {"pipeline.provenance": json.dumps(record)}), path)
    return path.read_bytes()


def recorded_folder(relative: str, command: str, *names: str) -> Callable[[Path], None]:
    """A folder `command` made whole: `names` (tables with its provenance) and its record
    (.assembly-pipeline.json) listing them, as io.outputs writes one."""
    def setup(root: Path) -> None:
        folder = root / relative
        folder.mkdir(parents=True)
        files = {name: hashlib.sha256(pipeline_table(folder / name, command)).hexdigest() for name in names}
        (folder / ".assembly-pipeline.json").write_text(json.dumps(
            {"package": "assembly-pipeline", "version": "1", "command": command, "files": files}))
    return setup


# ------------------------------------------------------------------ the commands


def study_flag(command: str) -> tuple[str, str]:
    return ("--study-toml" if command == "review" else "--study", "{root}/study.toml")


def reproduce(*extra: str, out: str = "{root}/result") -> tuple[str, ...]:
    return ("study", "reproduce", "--data", "{root}/data", "--out", out, "--trials", "2",
            *study_flag("study"), *extra)


def run_ann(*extra: str, out: str = "{root}/out") -> tuple[str, ...]:
    return ("run", "{root}/ann/P01", "--out", out, "--trials", "2", *study_flag("run"), *extra)


def stage(command: str, where: str, *extra: str, out: str | None = None) -> tuple[str, ...]:
    return (command, f"{{root}}/{where}/P01", "--out", out or f"{{root}}/{where}/out",
            *study_flag(command), *extra)


def simulate_session(*extra: str) -> tuple[str, ...]:
    return ("simulate", "session", "--out", "{root}/simulated", *study_flag("simulate"), *extra)


def query_to(flag: str, target: str) -> tuple[str, ...]:
    return ("query", "select * from summary", "--out", "{root}/q", flag, target)


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]
    code: int
    file: str | None   # the line's FILE ({root}-relative), or None
    where: str | None  # its WHERE, literally
    what: str          # its WHAT, a regular expression
    setup: Callable[[Path], None] | None = None
    new: tuple[str, ...] = ()  # files the command is expected to write (exit 0 or 1)
    marks: tuple[pytest.MarkDecorator, ...] = ()


Q = "{root}/" + SURVEY
QS = "{root}/ann/P01/../../" + SURVEY  # the survey as the session names it
ANN = "{root}/ann/P01/session.toml"
CANON_CSV = "{root}/ann/P01/canonical.csv"
CORR = "{root}/seg/P01/corrections.toml"
MCAP = "{root}/later/out/P01/canonical.mcap"
VIDEO = "{root}/vid/P01/canonical.mp4"
VID_MANIFEST = "{root}/vid/P01/session.toml"
STUDY = "{root}/study.toml"
ACTUAL_MCAP = ("vid/out/P01/actual.mcap",)
BOTH_MCAPS = ("vid/out/P01/actual.mcap", "vid/out/P01/canonical.mcap")
SERVED_RRD = "{root}/vid/out/P01/review.rrd"
NOT_SERVED = re.escape("not a regular file (a folder, FIFO or device is not served)")
NOT_RRD = re.escape("not a Rerun recording (it does not start with RRF2)")
NAME_RULE = re.escape("expected letters, digits, '_' or '-', starting with a letter or digit, "
                      "at most 64 characters (it becomes part of a file name)")
e = re.escape
NOT_AN_EXPORT = e("exists and is not an earlier export of `pipeline query`: left as it was "
                  "(pass --force to replace it, or choose another path)")


def over(kind: str, hint: str = "remove it or choose another path") -> str:
    return e(f"is {kind}, not a regular file: refusing to write over it (left as it was; {hint})")


SEG_DETECTIONS = "{root}/seg/out/P01/canonical.detections.parquet"
CORR_HINT = "put the corrections in a regular file corrections.toml of the session folder"
# A damaged recording (an unreadable MCAP too) fails that recording in detect and segment: exit 1,
# the others go on. Review, which reads one file, stops with exit 2.
DAMAGED_RECORDING = 1
# The command to run is printed as it can be run: the session folder and --out named.
RUN_INGEST_FIRST = r"missing: run `\S*pipeline\S* ingest \S+/P01 --out \S+` first"

CASES = [
    # ---------------------------------------------------------------- questionnaire
    Case("questionnaire-duplicate-column", reproduce(), 2, Q, "row 1, columns 19 and 20",
         e("duplicate column name 'Q7_1'"), edit_csv(SURVEY, survey_duplicate_after_q1)),
    Case("questionnaire-rating-above-scale", reproduce(), 2, Q, "line 5, participant P02, column Q14_5",
         e("rating 8 outside 1-7"), survey_cell(5, "Q14_5", "8")),
    Case("questionnaire-rating-below-scale", reproduce(), 2, Q, "line 4, participant P01, column Q7_1",
         e("rating 0 outside 1-7"), survey_cell(4, "Q7_1", "0")),
    Case("questionnaire-rating-text", reproduce(), 2, Q, "line 6, participant P03, column Q8_3",
         e("expected a rating 1-7, got 'lots'"), survey_cell(6, "Q8_3", "lots")),
    Case("questionnaire-rating-fraction", reproduce(), 2, Q, "line 4, participant P01, column Q7_1",
         e("expected a rating 1-7, got '4.5'"), survey_cell(4, "Q7_1", "4.5")),
    # a value is quoted up to 200 characters, then its length
    Case("questionnaire-rating-huge", reproduce(), 2, Q, "line 4, participant P01, column Q7_1",
         e("rating " + "9" * 200 + "…(400 characters) outside 1-7"), survey_cell(4, "Q7_1", "9" * 400)),
    Case("questionnaire-rating-missing", reproduce(), 2, Q, "line 4, participant P01, column Q14_1",
         e("missing physical rating of 'insert main wing'"), survey_cell(4, "Q14_1", "")),
    Case("questionnaire-rating-with-newline", reproduce(), 2, Q, "line 4, participant P01, column Q7_1",
         e("expected a rating 1-7, got '3\\n4'"), survey_cell(4, "Q7_1", "3\n4")),
    Case("questionnaire-participant-negative", reproduce(), 2, Q, "line 5, column Q1",
         e("expected a participant number (0, 1, 2, ...), got '-4'"), survey_cell(5, "Q1", "-4")),
    Case("questionnaire-participant-text", reproduce(), 2, Q, "line 5, column Q1",
         e("expected a participant number (0, 1, 2, ...), got 'P2'"), survey_cell(5, "Q1", "P2")),
    Case("questionnaire-participant-duplicated", reproduce(), 2, Q, "line 6, participant P01, column Q1",
         e("duplicated participant"), survey_cell(6, "Q1", "1")),
    Case("questionnaire-rating-column-missing", reproduce(), 2, Q, "column Q14_5",
         e("physical rating of 'screw propeller' (actual) is missing"), survey_drop("Q14_5")),
    Case("questionnaire-id-column-missing", reproduce(), 2, Q, "column Q1",
         e("participant id column (questionnaire.participant_column) is missing"), survey_drop("Q1")),
    Case("questionnaire-explanation-column-missing", reproduce(), 2, Q, "column Q9",
         e("explanation column is missing"), survey_drop("Q9")),
    Case("questionnaire-no-importid-row", reproduce(), 2, Q, "row 3",
         e('expected the Qualtrics ImportId header row ({"ImportId": ...})'),
         edit_csv(SURVEY, lambda rows: rows.pop(2))),
    Case("questionnaire-empty", reproduce(), 2, Q, None,
         e("expected a Qualtrics legacy export with three header rows"), write(SURVEY, "")),
    Case("questionnaire-binary", reproduce(), 2, Q, "line 1",
         e("not UTF-8 text (byte 0xa8): export the responses as CSV in UTF-8"),
         write(SURVEY, random_bytes())),
    Case("questionnaire-control-character", reproduce(), 2, Q, "line 4, participant P01, column Q7_1",
         e("expected a rating 1-7, got '3\\x00'"), survey_cell(4, "Q7_1", "3\x00")),
    Case("questionnaire-own-row-in-a-session-run", run_ann(), 2, QS, "line 4, participant P01, column Q7_1",
         e("rating 9 outside 1-7"), survey_cell(4, "Q7_1", "9")),
    Case("questionnaire-session-participant-absent", run_ann(), 2, QS, "participant P09",
         e("not in the export (no row has it in column Q1)"),
         replace("ann/P01/session.toml", '"P01"', '"P09"')),
    Case("questionnaire-file-missing", run_ann(), 2, ANN, "questionnaire",
         "file not found: .*survey_data.csv",
         delete(SURVEY)),

    # ---------------------------------------------------------------- demonstrations, published layout
    Case("published-demo-missing-row", reproduce(), 2, "{root}/data/canonical_demos.csv", None,
         e("expected 6 rows (steps of the canonical task), got 5"),
         edit_csv("data/canonical_demos.csv", lambda rows: rows.pop())),
    Case("published-demo-not-an-id", reproduce(), 2, "{root}/data/canonical_demos.csv",
         "row 2, column 1, participant P01", e("expected an action id 0-5 of the canonical task, got 'x'"),
         edit_csv("data/canonical_demos.csv", lambda rows: rows[1].__setitem__(0, "x"))),
    Case("published-demo-superscript-digit", reproduce(), 2, "{root}/data/complex_demos.csv",
         "row 1, column 2, participant P02", e("expected an action id 0-7 of the actual task, got '²'"),
         edit_csv("data/complex_demos.csv", lambda rows: rows[0].__setitem__(1, "²"))),
    Case("published-demo-id-out-of-range", reproduce(), 2, "{root}/data/canonical_demos.csv",
         "row 1, column 3, participant P03", e("expected an action id 0-5 of the canonical task, got '9'"),
         edit_csv("data/canonical_demos.csv", lambda rows: rows[0].__setitem__(2, "9"))),
    Case("published-demo-infeasible", reproduce(), 2, "{root}/data/canonical_demos.csv",
         "participant P01, step 0, action 3 'screw long bolt'", "infeasible canonical demonstration: .*",
         edit_csv("data/canonical_demos.csv", lambda rows: [
             row.__setitem__(0, str(a)) for row, a in zip(rows, (3, 0, 1, 4, 2, 5), strict=True)])),
    Case("published-demo-missing-column", reproduce(), 2, "{root}/data/canonical_demos.csv",
         "row 3, column 3, participant P03", e("missing: expected one column per participant (3), got 2"),
         edit_csv("data/canonical_demos.csv", lambda rows: rows[2].pop())),
    Case("published-demo-extra-column", reproduce(), 2, "{root}/data/complex_demos.csv", None,
         e("4 columns but the questionnaire has 3 participants"),
         edit_csv("data/complex_demos.csv", lambda rows: [row.append("0") for row in rows])),
    Case("published-demo-file-missing", reproduce(), 2, "{root}/data/complex_demos.csv", None,
         "missing: expected the published layout .*", delete("data/complex_demos.csv")),
    Case("published-demo-binary", reproduce(), 2, "{root}/data/complex_demos.csv", None,
         "not a readable CSV file: .*", write("data/complex_demos.csv", random_bytes())),

    # ---------------------------------------------------------------- demonstrations, session CSV
    Case("session-demo-t-start-inf", run_ann(), 2, CANON_CSV, "line 2, column t_start",
         e("expected a finite number of seconds, got 'inf'"),
         write("ann/P01/canonical.csv", "step,action,t_start\n0,0,inf\n1,1,2\n")),
    Case("session-demo-t-start-nan", run_ann(), 2, CANON_CSV, "line 3, column t_start",
         e("expected a finite number of seconds, got 'nan'"),
         write("ann/P01/canonical.csv", "step,action,t_start\n0,0,1\n1,1,nan\n")),
    Case("session-demo-t-end-overflow", run_ann(), 2, CANON_CSV, "line 2, column t_end",
         e("expected a finite number of seconds, got '1e400'"),
         write("ann/P01/canonical.csv", "step,action,t_start,t_end\n0,0,1,1e400\n")),
    Case("session-demo-negative-time", run_ann(), 2, CANON_CSV, "line 2, column t_start",
         e("expected seconds >= 0, got -1.0"),
         write("ann/P01/canonical.csv", "step,action,t_start\n0,0,-1\n")),
    Case("session-demo-end-before-start", run_ann(), 2, CANON_CSV, "line 2",
         e("t_end 1.0 is before t_start 2.0"),
         write("ann/P01/canonical.csv", "step,action,t_start,t_end\n0,0,2,1\n")),
    Case("session-demo-unknown-action", run_ann(), 2, CANON_CSV, "line 3, participant P01, column action",
         "unknown action 'fly' for the canonical task .*",
         write("ann/P01/canonical.csv", "step,action\n0,0\n1,fly\n")),
    Case("session-demo-no-step-column", run_ann(), 2, CANON_CSV, "header",
         e("missing column 'step' (expected step,action[,t_start,t_end])"),
         write("ann/P01/canonical.csv", "n,action\n0,0\n")),
    Case("session-demo-step-gap", run_ann(), 2, CANON_CSV, "column step",
         e("expected consecutive steps from 0 or 1, got [0, 2]"),
         write("ann/P01/canonical.csv", "step,action\n0,0\n2,1\n")),
    Case("session-demo-superscript-step", run_ann(), 2, CANON_CSV, "line 2, column step",
         e("expected an integer, got '²'"), write("ann/P01/canonical.csv", "step,action\n²,0\n")),
    Case("session-demo-infeasible", run_ann(), 2, CANON_CSV,
         "participant P01, step 0, action 3 'screw long bolt'", "infeasible canonical demonstration: .*",
         write("ann/P01/canonical.csv", "step,action\n0,3\n1,0\n2,1\n3,4\n4,2\n5,5\n")),
    Case("session-demo-empty", run_ann(), 2, CANON_CSV, None,
         e("empty file: expected a header 'step,action[,t_start,t_end]'"),
         write("ann/P01/canonical.csv", "")),
    Case("session-demo-binary", run_ann(), 2, CANON_CSV, None, "not a readable CSV file: .*",
         write("ann/P01/canonical.csv", random_bytes())),

    # ---------------------------------------------------------------- study.toml
    Case("study-not-toml", reproduce(), 2, STUDY, None, "not valid TOML: .*",
         write("study.toml", "name = \n")),
    Case("study-not-utf8", reproduce(), 2, STUDY, None, "not valid TOML: .*",
         write("study.toml", b"\xff\xfe")),
    Case("study-missing", reproduce(), 2, STUDY, None,
         e("cannot read study file (No such file or directory)"),
         delete("study.toml")),
    Case("study-escaping-task-key", stage("ingest", "vid"), 2, STUDY, "rig.tasks",
         e("key '../../ESCAPED': ") + NAME_RULE, escaping_task_key),
    Case("study-unknown-required-action", reproduce(), 2, STUDY, "tasks.actual.actions[4].requires[0]",
         e("unknown action 'insert bolt'"),
         replace("study.toml", 'action = "insert long bolt into main wing", count',
                 'action = "insert bolt", count')),
    Case("study-unknown-canonical-task", reproduce(), 2, STUDY, "canonical_task",
         "unknown task 'warmup' .*", replace("study.toml", 'canonical_task = "canonical"',
                                             'canonical_task = "warmup"')),
    Case("study-participant-format-escapes", reproduce(), 2, STUDY, "questionnaire.participant_format",
         e("'../P{:02d}' makes '../P00' of User ID 0: ") + NAME_RULE,
         replace("study.toml", 'participant_format = "P{:02d}"', 'participant_format = "../P{:02d}"')),
    Case("study-scale-reversed", reproduce(), 2, STUDY, "questionnaire.scale",
         e("expected [low, high] with low < high, got [7, 1]"),
         replace("study.toml", "scale = [1, 7]", "scale = [7, 1]")),
    Case("study-detector-nan", stage("detect", "later", "--force"), 2, STUDY, "detector.quad_sigma",
         e("expected a finite number, got nan"),
         replace("study.toml", "quad_sigma = 0.0", "quad_sigma = nan")),
    Case("study-detector-threads", stage("detect", "later", "--force"), 2, STUDY, "detector.threads",
         e("2: expected 1 (pupil-apriltags 1.0.4's thread pool can crash the process on a detector's "
           "first frame, AprilRobotics/apriltag#70; detection runs in parallel over processes instead: "
           "--workers)"),
         replace("study.toml", "threads = 1 ", "threads = 2 ")),

    # ---------------------------------------------------------------- session.toml
    Case("session-not-toml", run_ann(), 2, ANN, None, "not valid TOML: .*",
         write("ann/P01/session.toml", "[")),
    Case("session-manifest-missing", ("run", "{root}/ann", *study_flag("run")), 2, "{root}/ann/session.toml",
         None, e("cannot read session manifest (No such file or directory)")),
    Case("session-participant-newline", run_ann(), 2, ANN, "participant", e("'P01\\n': ") + NAME_RULE,
         replace("ann/P01/session.toml", '"P01"', '"P01\\n"')),
    Case("session-participant-escapes", run_ann(), 2, ANN, "participant", e("'../P01': ") + NAME_RULE,
         replace("ann/P01/session.toml", '"P01"', '"../P01"')),
    Case("session-unknown-task", run_ann(), 2, ANN, "recordings.airplane", "unknown task 'airplane' .*",
         replace("ann/P01/session.toml", "[recordings.actual]", "[recordings.airplane]")),
    Case("session-video-and-demonstration", run_ann(), 2, ANN, "recordings.canonical",
         ".* is valid under each of .*", replace("ann/P01/session.toml", 'demonstration = "canonical.csv"',
                                                 'demonstration = "canonical.csv"\nvideo = "c.mp4"')),
    Case("session-unknown-key", run_ann(), 2, ANN, "(top level)", "Additional properties are not allowed .*",
         replace("ann/P01/session.toml", 'participant = "P01"', 'participant = "P01"\ncolour = true')),
    Case("session-start-time-text", run_ann(), 2, ANN, "recordings.canonical.start_time",
         "expected an RFC 3339 time .*", replace("ann/P01/session.toml", 'demonstration = "canonical.csv"',
                                                 'demonstration = "canonical.csv"\nstart_time = "noon"')),
    Case("session-start-time-before-1970", run_ann(), 2, ANN, "recordings.canonical.start_time",
         e("expected a time between 1970-01-01 and 2262-04-11, got 1969-12-31T23:59:59+00:00"),
         replace("ann/P01/session.toml", 'demonstration = "canonical.csv"',
                 'demonstration = "canonical.csv"\nstart_time = 1969-12-31T23:59:59Z')),
    Case("session-simulated-width-huge", run_ann(), 2, ANN, "simulated.width",
         e("100000 is greater than the maximum of 3840"),
         write("ann/P01/session.toml", MANIFEST_ANN + "[simulated]\nseed = 1\nwidth = 100000\n")),
    Case("session-simulated-fps-zero", run_ann(), 2, ANN, "simulated.fps",
         e("0 is less than the minimum of 1"),
         write("ann/P01/session.toml", MANIFEST_ANN + "[simulated]\nseed = 1\nfps = 0\n")),
    Case("session-camera-nan", run_ann(), 2, ANN, "camera.fx", e("expected a finite number, got nan"),
         write("ann/P01/session.toml", MANIFEST_ANN + "[camera]\nfx = nan\nfy = 1.0\ncx = 1.0\ncy = 1.0\n")),
    Case("session-image-fps-inf", stage("ingest", "vid"), 2, "{root}/vid/P01/session.toml",
         "recordings.canonical.fps", e("expected a finite number, got inf"),
         replace("vid/P01/session.toml", 'video = "canonical.mp4"', 'video = "canonical.mp4"\nfps = inf')),
    Case("session-demonstration-missing", run_ann(), 2, ANN, "recordings.canonical.demonstration",
         "file not found: .*canonical.csv", delete("ann/P01/canonical.csv")),
    Case("session-video-missing", stage("ingest", "vid"), 2, "{root}/vid/P01/session.toml",
         "recordings.canonical.video", "file not found: .*canonical.mp4", delete("vid/P01/canonical.mp4")),

    # ---------------------------------------------------------------- corrections.toml
    Case("corrections-not-toml", stage("segment", "seg"), 2, CORR, None, "not valid TOML: .*",
         write("seg/P01/corrections.toml", "x = \n")),
    Case("corrections-unknown-task", stage("segment", "seg"), 2, CORR, "airplane",
         "unknown task 'airplane' .*",
         write("seg/P01/corrections.toml", "[[airplane]]\nstep = 0\n")),
    Case("corrections-escaping-key", stage("segment", "seg"), 2, CORR, "(top level)",
         e("key '../x': ") + NAME_RULE, write("seg/P01/corrections.toml", '[["../x"]]\nstep = 0\n')),
    Case("corrections-t-start-inf", stage("segment", "seg"), 2, CORR, "canonical[0].t_start",
         e("expected a finite number, got inf"),
         write("seg/P01/corrections.toml", "[[canonical]]\nstep = 0\nt_start = inf\n")),
    Case("corrections-negative-step", stage("segment", "seg"), 2, CORR, "canonical[0].step",
         e("-1 is less than the minimum of 0"),
         write("seg/P01/corrections.toml", "[[canonical]]\nstep = -1\n")),
    Case("corrections-unknown-action", stage("segment", "seg"), 2, CORR, "canonical[0].action",
         "unknown action 'fly' for task 'canonical' .*",
         write("seg/P01/corrections.toml", '[[canonical]]\nstep = 0\naction = "fly"\n')),
    Case("corrections-insert-without-action", stage("segment", "seg"), 2, CORR, "canonical[0]",
         e("'action' is a required property"),
         write("seg/P01/corrections.toml", '[[canonical]]\nop = "insert"\nstep = 0\n')),
    Case("corrections-step-out-of-range", stage("segment", "seg"), 2, CORR, "canonical[0].step",
         e("step 99 is out of range: the segmentation of 'canonical' has 6 steps (0..5)"),
         write("seg/P01/corrections.toml", "[[canonical]]\nstep = 99\naction = 1\n")),
    Case("corrections-guard-mismatch", stage("segment", "seg"), 2, CORR, "canonical[0].was",
         "step 0 is now 'insert long bolt into large box', not 'screw long bolt': .*",
         write("seg/P01/corrections.toml", '[[canonical]]\nstep = 0\naction = 0\nwas = "screw long bolt"\n')),
    Case("corrections-infeasible", stage("segment", "seg"), 2, CORR, "canonical[0]",
         e("after corrections the 'canonical' sequence is infeasible at step 0 ('screw long bolt'): ") + ".+",
         write("seg/P01/corrections.toml", '[[canonical]]\nstep = 0\naction = "screw long bolt"\n')),

    # ---------------------------------------------------------------- videos (the other recording goes on)
    Case("video-zero-bytes", stage("ingest", "vid"), 1, VIDEO, "container", "not a readable video .*",
         write("vid/P01/canonical.mp4", b""), new=ACTUAL_MCAP),
    Case("video-text-file", stage("ingest", "vid"), 1, VIDEO, "container", "not a readable video .*",
         write("vid/P01/canonical.mp4", "this is not a video\n"), new=ACTUAL_MCAP),
    Case("video-truncated-index-at-end", stage("ingest", "vid"), 1, VIDEO, "container",
         "not a readable video .*", steps(copy("sources/long.mp4", "vid/P01/canonical.mp4"),
                                          cut("vid/P01/canonical.mp4")), new=ACTUAL_MCAP),
    Case("video-truncated-index-at-front", stage("ingest", "vid"), 1, VIDEO, None,
         r"frame \d+ \([\d.]+ s\): " + e("corrupt or cut-off packet; --salvage keeps the readable parts"),
         steps(copy("sources/fast.mp4", "vid/P01/canonical.mp4"), cut("vid/P01/canonical.mp4")),
         new=ACTUAL_MCAP),
    Case("video-truncated-index-at-front-salvaged", stage("ingest", "vid", "--salvage"), 0, None, None,
         r"warning: canonical\.mp4: frames \d+- \([\d.]+ s to the end\) damaged "
         r"\(corrupt or cut-off packet\): dropped \d+ frames; kept the readable prefix",
         steps(copy("sources/fast.mp4", "vid/P01/canonical.mp4"), cut("vid/P01/canonical.mp4")),
         new=BOTH_MCAPS),
    Case("video-corrupt-middle", stage("ingest", "vid"), 1, VIDEO, None, ".+",
         corrupt_middle("sources/long.mp4", "vid/P01/canonical.mp4"), new=ACTUAL_MCAP),
    Case("video-corrupt-middle-salvaged", stage("ingest", "vid", "--salvage"), 0, None, None,
         r"warning: canonical\.mp4: .+", corrupt_middle("sources/long.mp4", "vid/P01/canonical.mp4"),
         new=BOTH_MCAPS),
    Case("video-audio-only", stage("ingest", "vid"), 1, VIDEO, "container", e("no video stream found"),
         copy("sources/audio.mp4", "vid/P01/canonical.mp4"), new=ACTUAL_MCAP),
    Case("video-unsupported-codec", stage("ingest", "vid"), 1, VIDEO, "stream 0",
         e("unsupported codec 'mpeg4' (expected H.264, H.265 or MJPEG)"),
         copy("sources/mpeg4.avi", "vid/P01/canonical.mp4"), new=ACTUAL_MCAP),
    Case("video-empty-image-folder", stage("ingest", "vid"), 2, "{root}/vid/P01/frames", None,
         r"no images found \(expected numbered \.png/\.jpg files\)",
         steps(lambda root: (root / "vid/P01/frames").mkdir(),
               replace("vid/P01/session.toml", '"canonical.mp4"', '"frames"'))),

    # ---------------------------------------------------------------- MCAP and Parquet inputs to later stages
    Case("mcap-truncated-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP, None,
         r"not a readable MCAP file \(.+\)", cut("later/out/P01/canonical.mcap")),
    Case("mcap-truncated-near-end-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP, None,
         r"not a readable MCAP file \(.+\)", cut("later/out/P01/canonical.mcap", 0.97)),
    Case("mcap-not-an-mcap-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP, None,
         r"not a readable MCAP file \(InvalidMagic: .+\)",
         write("later/out/P01/canonical.mcap", "this is not an MCAP file\n")),
    Case("mcap-shorter-than-its-magic-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING,
         MCAP, None,
         r"not a readable MCAP file \(struct.error: .+\)", write("later/out/P01/canonical.mcap", "MCAP\n")),
    Case("mcap-empty-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP, None,
         e("not a readable MCAP file (EndOfFile)"), write("later/out/P01/canonical.mcap", b"")),
    Case("mcap-no-video-channel-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP, None,
         e("no /overhead/video channel; run `pipeline ingest` first"), drop_video_channel),
    Case("mcap-without-tags-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP, None,
         ".*corner tags.*"),
    Case("mcap-missing-detect", stage("detect", "later"), 2, MCAP, None,
         RUN_INGEST_FIRST, delete("later/out/P01/canonical.mcap")),
    Case("mcap-truncated-review", stage("review", "later"), 2, MCAP, None, r"not a readable MCAP file \(.+\)",
         cut("later/out/P01/canonical.mcap")),
    Case("mcap-truncated-segment", stage("segment", "later"), DAMAGED_RECORDING, MCAP, None,
         r"not a readable MCAP file \(.+\)",
         steps(copy("seg/out/P01/canonical.detections.parquet", "later/out/P01/canonical.detections.parquet"),
               cut("later/out/P01/canonical.mcap"))),
    Case("detections-missing-segment", stage("segment", "seg"), 2,
         "{root}/seg/out/P01/canonical.detections.parquet", None,
         r"missing: run `\S*pipeline\S* detect \S+/P01 --out \S+/out` first",
         delete("seg/out/P01/canonical.detections.parquet")),
    Case("detections-not-parquet-segment", stage("segment", "seg"), DAMAGED_RECORDING,
         "{root}/seg/out/P01/canonical.detections.parquet", None,
         r"not a readable Parquet file \(.+\); redo it with "
         r"`\S*pipeline\S* detect \S+/P01 --out \S+/out --force`",
         write("seg/out/P01/canonical.detections.parquet", "garbage")),

    # ---------------------------------------------------------------- command-line options
    Case("option-trials-zero", reproduce("--trials", "0"), 2, None, None,
         e("--trials: expected an integer 1-10000, got '0'")),
    Case("option-trials-negative", run_ann("--trials", "-1"), 2, None, None,
         e("--trials: expected an integer 1-10000, got '-1'")),
    Case("option-seed-negative", reproduce("--seed", "-1"), 2, None, None,
         e("--seed: expected an integer 0-4294967295, got '-1'")),
    Case("option-workers-zero", stage("detect", "later", "--workers", "0"), 2, None, None,
         e("--workers: expected an integer 1-64, got '0'")),
    Case("option-fps-zero", simulate_session("--fps", "0"), 2, None, None,
         e("--fps: expected a number 1-120, got '0'")),
    Case("option-width-huge", simulate_session("--width", "100000"), 2, None, None,
         e("--width: expected an even integer 320-3840, got '100000'")),
    Case("option-participants-zero",
         ("simulate", "study", "--out", "{root}/simulated", "--participants", "0"),
         2, None, None, e("--participants: expected an integer 1-1000, got '0'")),
    Case("option-profile-unknown", simulate_session("--profile", "easy"), 2, None, None,
         e("--profile: invalid choice: 'easy' (choose from 'default', 'hard', 'real')")),
    Case("option-unknown", reproduce("--colour"), 2, None, "pipeline",
         e("unrecognized arguments: --colour (see pipeline --help)")),
    Case("option-session-missing", ("run",), 2, None, "pipeline run",
         e("the following arguments are required: session (see pipeline run --help)")),
    Case("option-sequence-not-ids", simulate_session("--canonical", "0,x"), 2, None, "--canonical",
         e("expected comma-separated action ids, got '0,x'")),
    Case("option-sequence-unknown-id", simulate_session("--canonical", "0,99"), 2, None, "--canonical",
         e("step 1: unknown action id 99")),
    Case("option-sequence-infeasible", simulate_session("--canonical", "3,0,1,4,2,5"), 2, None, "--canonical",
         e("step 0: 'screw long bolt' needs 'insert long bolt into large box' done (0 of 1 so far)")),

    # ---------------------------------------------------------------- output paths
    Case("out-is-a-file-detect", stage("detect", "later", out="{root}/notes.txt"), 2,
         "{root}/notes.txt/P01/canonical.mcap", None, RUN_INGEST_FIRST),
    # what h9a's messages will say is theirs to choose: the line names the path
    Case("out-is-a-file-reproduce", reproduce(out="{root}/notes.txt"), 2, None, None,
         r"\S*notes\.txt\S*: .+"),
    Case("out-is-the-data-reproduce", reproduce(out="{root}/data"), 2, None, None, r"\S*/data\S*: .+",),
    Case("out-is-a-file-run", run_ann(out="{root}/notes.txt"), 2, None, None, r"\S*notes\.txt\S*: .+",),
    Case("out-below-a-file-ingest", stage("ingest", "vid", out="{root}/notes.txt/out"), 2, None, None,
         r"\S*notes\.txt\S*: .+"),
    Case("out-without-study-tables-review", ("review", "--study", "{root}/data"), 2,
         "{root}/data/predictions.parquet", None,
         e("missing: run `pipeline study run` or `study reproduce`")),
    # ---- issue 17: writes
    Case("out-query-csv-over-an-mcap", query_to("--csv", MCAP), 2, MCAP, None, NOT_AN_EXPORT, query_tables),
    Case("out-query-parquet-over-a-table", query_to("--parquet", SEG_DETECTIONS), 2, SEG_DETECTIONS, None,
         NOT_AN_EXPORT, query_tables),
    Case("out-query-csv-over-a-users-file", query_to("--csv", "{root}/notes.txt"), 2, "{root}/notes.txt",
         None, NOT_AN_EXPORT, query_tables),
    Case("out-query-csv-over-a-symlink", query_to("--csv", "{root}/q/rows.csv"), 2, "{root}/q/rows.csv",
         None, over("a symlink"), steps(query_tables, symlink("q/rows.csv", "notes.txt"))),
    Case("out-query-parquet-over-a-fifo", query_to("--parquet", "{root}/rows.parquet"), 2,
         "{root}/rows.parquet", None, over("a FIFO"), steps(query_tables, fifo("rows.parquet"))),
    Case("out-query-parquet-to-a-terminal", query_to("--parquet", "-"), 2, None, "--parquet -",
         e("standard output is a terminal, not a place for Parquet's binary data: redirect it "
           "(> rows.parquet) or give a file name"), steps(query_tables, stdout_is_a_terminal)),
    Case("out-correct-over-a-symlink", stage("correct", "seg", "--task", "canonical", "--step", "0",
                                             "--action", "1"),
         2, CORR, None, over("a symlink", CORR_HINT), symlink("seg/P01/corrections.toml", "notes.txt")),
    Case("out-correct-over-a-fifo", stage("correct", "seg", "--task", "canonical", "--step", "0",
                                          "--action", "1"),
         2, CORR, None, over("a FIFO", CORR_HINT), fifo("seg/P01/corrections.toml")),
    Case("out-stage-output-over-a-symlink-segment", stage("segment", "seg"), 2,
         "{root}/seg/out/P01/canonical.actions.parquet", None, over("a symlink"),
         symlink("seg/out/P01/canonical.actions.parquet", "notes.txt")),
    Case("out-stage-output-over-a-fifo-detect", stage("detect", "later"), 2,
         "{root}/later/out/P01/canonical.detect.json", None, over("a FIFO"),
         fifo("later/out/P01/canonical.detect.json")),
    Case("out-stage-output-over-a-symlink-run", run_ann(), 2, "{root}/out/P01/predictions.parquet", None,
         over("a symlink"), symlink("out/P01/predictions.parquet", "notes.txt")),
    Case("out-stage-output-over-a-fifo-ingest", stage("ingest", "vid"), 2,
         "{root}/vid/out/P01/canonical.mcap", None, over("a FIFO"), fifo("vid/out/P01/canonical.mcap")),
    Case("out-scratch-symlink-study-run",
         ("study", "run", "{root}/ann", "--out", "{root}/sr", "--trials", "2", *study_flag("study")),
         2, "{root}/sr/.scratch", None, e("is a symlink, not a folder: the run's scratch folder must be one "
                                          "it can make (left as it was; remove it)"),
         symlink("sr/.scratch", "sources")),
    # ---- issue 17: ownership
    Case("out-run-tree-under-reproduce", reproduce(out="{root}/later/out"), 2, "{root}/later/out", "--out",
         e("holds P01/canonical.mcap (made by `pipeline run`) with no record (.assembly-pipeline.json) "
           "that `study reproduce` wrote them; this folder is replaced whole: ") + ".+"),
    Case("out-participant-folder-under-reproduce", reproduce(out="{root}/later/out/P01"), 2,
         "{root}/later/out/P01", "--out", e("holds canonical.mcap (made by `pipeline run`)") + ".+"),
    Case("out-renamed-copy-under-reproduce", reproduce(), 2, "{root}/result", "--out",
         e("holds weights_backup_before_rerun.parquet (made by `study reproduce`) that its record "
           "(.assembly-pipeline.json) of what `study reproduce` wrote here does not list; ") + ".+",
         steps(recorded_folder("result", "study reproduce", "weights.parquet"),
               copy("result/weights.parquet", "result/weights_backup_before_rerun.parquet"))),
    Case("out-simulate-study-folder-under-reproduce", reproduce(out="{root}/sim"), 2, "{root}/sim", "--out",
         e("was made by `simulate study` (its record .assembly-pipeline.json says so), and `study "
           "reproduce` replaces only a folder it made itself: choose another --out"),
         lambda root: shutil.copytree(root / "data", root / "sim")),
    Case("out-reproduce-folder-under-simulate-study",
         ("simulate", "study", "--out", "{root}/result", "--participants", "2", *study_flag("simulate")),
         2, "{root}/result", "--out",
         e("was made by `study reproduce` (its record .assembly-pipeline.json says so), and `simulate "
           "study` replaces only a folder it made itself: choose another --out"),
         recorded_folder("result", "study reproduce", "weights.parquet")),
    Case("out-simulate-study-folder-under-simulate-session-force",
         ("simulate", "session", "--out", "{root}/data", "--force", *study_flag("simulate")), 2,
         "{root}/data", "--out", e("was made by `simulate study` (its record .assembly-pipeline.json "
                                   "says so), and `simulate session` replaces only a folder it made itself")
         + ".+"),
    Case("out-study-run-folder-under-reproduce", reproduce(out="{root}/tree/study"), 2, "{root}/tree/study",
         "--out", e("was made by `study run`") + ".+",
         recorded_folder("tree/study", "study run", "weights.parquet", "status.parquet")),
    Case("out-reproduce-folder-under-run", run_ann(out="{root}/result"), 2, "{root}/result", "--out",
         e("was made whole by `study reproduce` (its record .assembly-pipeline.json says so), and "
           "`pipeline run` would write its participant folders into it: choose another --out"),
         recorded_folder("result", "study reproduce", "weights.parquet")),
    Case("out-simulate-study-folder-under-ingest", stage("ingest", "vid", out="{root}/data"), 2,
         "{root}/data", "--out", e("was made whole by `simulate study`") + ".+"),
    Case("session-participant-study", run_ann(), 2, ANN, "participant",
         e("participant id 'study': expected a name other than 'study' in any case (OUT/study/ holds the "
           "study tables of `study run`, and its swap would replace that participant's folder)"),
         replace("ann/P01/session.toml", '"P01"', '"study"')),
    Case("session-participant-study-capitalised", stage("ingest", "vid"), 2, "{root}/vid/P01/session.toml",
         "participant", e("participant id 'Study': expected a name other than 'study' in any case") + ".+",
         replace("vid/P01/session.toml", '"P01"', '"Study"')),
    Case("study-participant-format-reserved",
         ("simulate", "study", "--out", "{root}/simulated", "--participants", "2", *study_flag("simulate")),
         2, STUDY, "questionnaire.participant_format",
         e("'study{0!s:.0}' makes 'study' of User ID 1: expected a name other than 'study' in any case")
         + ".+",
         replace("study.toml", 'participant_format = "P{:02d}"', 'participant_format = "study{0!s:.0}"')),
    # ---- issue 17: serve
    # `--serve` only reads what it serves: anything but a readable .rrd is refused before a port opens
    Case("serve-review-is-a-folder", stage("review", "vid", "--serve"), 2, SERVED_RRD, None,
         NOT_SERVED, setup=lambda root: (root / "vid/out/P01/review.rrd").mkdir(parents=True)),
    Case("serve-review-not-a-recording", stage("review", "vid", "--serve"), 2, SERVED_RRD, None,
         NOT_RRD, setup=write("vid/out/P01/review.rrd", "a user's notes, not a recording\n")),
    Case("serve-review-empty", stage("review", "vid", "--serve"), 2, SERVED_RRD, None, NOT_RRD,
         setup=write("vid/out/P01/review.rrd", b"")),
    Case("serve-review-an-mcap", stage("review", "later", "--serve"), 2, "{root}/later/out/P01/review.rrd",
         None, NOT_RRD, setup=copy("later/out/P01/canonical.mcap", "later/out/P01/review.rrd")),
    Case("serve-study-review-not-a-recording", ("review", "--study", "{root}/st", "--serve"), 2,
         "{root}/st/study/study.rrd", None, NOT_RRD, setup=write("st/study/study.rrd", random_bytes())),
    # ---- issue 17: inputs
    # Only regular files (or an image folder) are read: a FIFO, socket or device is refused at once.
    Case("video-fifo", stage("ingest", "vid"), 2, VID_MANIFEST, "recordings.canonical.video",
         e("not a regular file (a FIFO): ") + r"\S+/vid/P01/canonical\.mp4", fifo("vid/P01/canonical.mp4")),
    Case("video-device", stage("ingest", "vid"), 2, VID_MANIFEST, "recordings.canonical.video",
         e("not a regular file (a character device): /dev/null"),
         replace("vid/P01/session.toml", '"canonical.mp4"', '"/dev/null"')),
    Case("video-socket", stage("ingest", "vid"), 2, VID_MANIFEST, "recordings.canonical.video",
         e("not a regular file (a socket): ") + r"\S+/canonical\.mp4", unix_socket("vid/P01/canonical.mp4")),
    Case("video-fifo-in-image-folder", stage("ingest", "vid"), 2, "{root}/vid/P01/frames/frame0004.png", None,
         e("not a regular file (a FIFO)"),
         steps(image_folder("vid/P01/frames", range(8)), fifo("vid/P01/frames/frame0004.png"))),
    Case("video-image-folder-number-twice", stage("ingest", "vid"), 2, "{root}/vid/P01/frames", "frame 3",
         e("two images have this frame number (frame0003.png, frame3.png)"),
         steps(image_folder("vid/P01/frames", range(8)),
               copy("vid/P01/frames/frame0003.png", "vid/P01/frames/frame3.png"))),
    Case("video-image-folder-gap", stage("ingest", "vid"), 0, None, None,
         e("warning: frames: 3 frames missing (frames 10-12): later frames keep their times "
           "(frame n at n / fps)"),
         image_folder("vid/P01/frames", [n for n in range(30) if not 10 <= n <= 12]), new=BOTH_MCAPS),
    Case("video-timestamps-go-back", stage("ingest", "vid"), 0, None, None,
         e("warning: canonical.mkv: frames 40-49: timestamps out of order (1.200 s early); re-stamped "
           "in order between the frames around them"),
         mkv_with_stamps("vid/P01/canonical.mkv", {i: -1200 for i in range(40, 50)}), new=BOTH_MCAPS),
    Case("video-timestamps-jump-ahead", stage("ingest", "vid"), 1, "{root}/vid/P01/canonical.mkv",
         "frame 50 (1.667 s)", r"timestamps go back 1\.16\d s after 2\.83\d s and leave no room to "
         r"re-stamp 36 frames in order \(the video's timestamps are damaged\)",
         mkv_with_stamps("vid/P01/canonical.mkv", {i: 1200 for i in range(40, 50)}), new=ACTUAL_MCAP),
    Case("questionnaire-fifo", reproduce(), 2, Q, None, e("not a regular file (a FIFO)"), fifo(SURVEY)),
    Case("questionnaire-fifo-in-a-session-run", run_ann(), 2, ANN, "questionnaire",
         e("not a regular file (a FIFO): ") + r"\S+/survey_data\.csv", fifo(SURVEY)),
    Case("published-demo-fifo", reproduce(), 2, "{root}/data/complex_demos.csv", None,
         e("not a regular file (a FIFO)"), fifo("data/complex_demos.csv")),
    Case("session-demo-fifo", run_ann(), 2, ANN, "recordings.canonical.demonstration",
         e("not a regular file (a FIFO): ") + r"\S+/canonical\.csv", fifo("ann/P01/canonical.csv")),
    Case("session-manifest-fifo", run_ann(), 2, ANN, None, e("not a regular file (a FIFO)"),
         fifo("ann/P01/session.toml")),
    Case("study-fifo", reproduce(), 2, STUDY, None, e("not a regular file (a FIFO)"), fifo("study.toml")),
    Case("study-device", reproduce()[:-2] + ("--study", "/dev/null"), 2, "/dev/null", None,
         e("not a regular file (a character device)")),
    Case("corrections-fifo", stage("segment", "seg"), 2, CORR, None, e("not a regular file (a FIFO)"),
         fifo("seg/P01/corrections.toml")),
    Case("mcap-fifo-detect", stage("detect", "later", "--force"), 2, MCAP, None,
         e("not a regular file (a FIFO)"), fifo("later/out/P01/canonical.mcap")),
    Case("detections-fifo-segment", stage("segment", "seg"), 2,
         "{root}/seg/out/P01/canonical.detections.parquet", None, e("not a regular file (a FIFO)"),
         fifo("seg/out/P01/canonical.detections.parquet")),
    # ---- issue 17: signals
    # ---- issue 17: one line
    Case("questionnaire-answer-over-128k", reproduce(), 2, Q, "line 5",
         e("a cell over 131072 characters (Python's CSV limit for one answer)"),
         survey_cell(5, "Q9", "why " * 40_000)),
    Case("questionnaire-cp1252", reproduce(), 2, Q, "line 6",
         e("not UTF-8 text (byte 0xe9, 'é' in Windows-1252): export the responses as CSV in UTF-8"),
         survey_as("cp1252", 6, "Q9", "It was a café of parts")),
    Case("questionnaire-semicolons", reproduce(), 2, Q, "line 1",
         e("not comma-separated: the header row is separated by semicolons "
           "(export the responses as CSV with commas)"),
         survey_as("utf-8", 4, "Q9", "ok", delimiter=";")),
    Case("questionnaire-tabs", reproduce(), 2, Q, "line 1",
         e("not comma-separated: the header row is separated by tabs "
           "(export the responses as CSV with commas)"),
         survey_as("utf-8", 4, "Q9", "ok", delimiter="\t")),
    Case("study-nested-arrays", reproduce(), 2, STUDY, None,
         e("arrays or inline tables nested too deeply to read (expected at most 32 levels)"),
         nested_toml("study.toml", "deep", 2000, arrays=True)),
    Case("study-nested-tables", reproduce(), 2, STUDY, "deep" + ".a" * 32,
         e("nested more than 32 levels deep (tables and arrays within each other; expected at most 32)"),
         nested_toml("study.toml", "deep", 5000, arrays=False)),
    Case("session-nested-arrays", run_ann(), 2, ANN, None,
         e("arrays or inline tables nested too deeply to read (expected at most 32 levels)"),
         nested_toml("ann/P01/session.toml", "deep", 2000, arrays=True)),
    Case("session-nested-tables", run_ann(), 2, ANN, "deep" + ".a" * 32,
         e("nested more than 32 levels deep (tables and arrays within each other; expected at most 32)"),
         nested_toml("ann/P01/session.toml", "deep", 5000, arrays=False)),
    Case("corrections-nested-arrays", stage("segment", "seg"), 2, CORR, None,
         e("arrays or inline tables nested too deeply to read (expected at most 32 levels)"),
         write("seg/P01/corrections.toml", "x = " + "[" * 2000 + "]" * 2000 + "\n")),
    Case("corrections-nested-tables", stage("segment", "seg"), 2, CORR, "canonical" + ".a" * 32,
         e("nested more than 32 levels deep (tables and arrays within each other; expected at most 32)"),
         write("seg/P01/corrections.toml", ".".join(["canonical"] + ["a"] * 5000) + " = 1\n")),
    Case("session-participant-megabytes", run_ann(), 2, ANN, "participant",
         e("'" + "P" * 200 + "…(3000000 characters)': ") + NAME_RULE,
         replace("ann/P01/session.toml", '"P01"', '"' + "P" * 3_000_000 + '"')),
    Case("study-task-key-megabytes", stage("ingest", "vid"), 2, STUDY, "rig.tasks",
         e("key '" + "T" * 200 + "…(3000000 characters)': ") + NAME_RULE,
         replace("study.toml", "[rig.tasks.canonical]", "[rig.tasks." + "T" * 3_000_000 + "]")),
    Case("session-video-name-too-long", stage("ingest", "vid"), 2, "{root}/vid/P01/session.toml",
         "recordings.canonical.video", r"File name too long: \S{200}…\(\d+ characters\)",
         replace("vid/P01/session.toml", '"canonical.mp4"', '"' + "c" * 300 + '.mp4"')),
    Case("mcap-header-length-huge-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP,
         None, e("not a readable MCAP file (RecordLengthLimitExceeded: HEADER record has length "
                 "4611686018427387904 that exceeds limit 4294967296)"),
         mcap_u64("later/out/P01/canonical.mcap", "header-length", 2**62)),
    Case("mcap-header-length-huge-segment", stage("segment", "later"), DAMAGED_RECORDING, MCAP, None,
         e("not a readable MCAP file (RecordLengthLimitExceeded: HEADER record has length "
           "4611686018427387904 that exceeds limit 4294967296)"),
         steps(copy("seg/out/P01/canonical.detections.parquet", "later/out/P01/canonical.detections.parquet"),
               mcap_u64("later/out/P01/canonical.mcap", "header-length", 2**62))),
    Case("mcap-header-length-huge-review", stage("review", "later"), 2, MCAP, None,
         e("not a readable MCAP file (RecordLengthLimitExceeded: HEADER record has length "
           "4611686018427387904 that exceeds limit 4294967296)"),
         mcap_u64("later/out/P01/canonical.mcap", "header-length", 2**62)),
    # the seek to 2**62 fails (EINVAL) where the file system cannot hold such an offset, else
    # reads nothing: either way the recording fails with its line
    Case("mcap-summary-start-huge-detect", stage("detect", "later", "--force"), DAMAGED_RECORDING, MCAP,
         None, r"not a readable MCAP file \(.+\)",
         mcap_u64("later/out/P01/canonical.mcap", "summary-start", 2**62)),
    Case("mcap-summary-start-huge-segment", stage("segment", "later"), DAMAGED_RECORDING, MCAP, None,
         r"not a readable MCAP file \(.+\)",
         steps(copy("seg/out/P01/canonical.detections.parquet", "later/out/P01/canonical.detections.parquet"),
               mcap_u64("later/out/P01/canonical.mcap", "summary-start", 2**62))),
    Case("option-scheduler-ucx", ("study", "run", "{root}/vid", "--out", "{root}/o", "--scheduler",
                                  "ucx://127.0.0.1:8786"), 2, None, "--scheduler",
         e("expected tcp://HOST:PORT, got 'ucx://127.0.0.1:8786' (plain TCP is the only scheme "
           "`study run` supports: tls://, wss://, ucx:// and ws:// need security or transport settings "
           "it does not take)")),
    Case("option-scheduler-tls", ("study", "run", "{root}/vid", "--out", "{root}/o", "--scheduler",
                                  "tls://127.0.0.1:8786"), 2, None, "--scheduler",
         e("expected tcp://HOST:PORT, got 'tls://127.0.0.1:8786' ") + r"\(.+\)"),
    Case("out-not-utf8-run", run_ann(out="{root}/out\udcff"), 2, None, None,
         r"--out: '\S+/out\\xff' " + e("is not UTF-8 (byte 0xff): the pipeline records its output paths "
                                         "as UTF-8 text; choose a folder whose name is")),
    Case("out-not-utf8-reproduce", reproduce(out="{root}/r\udcfe"), 2, None, None,
         r"--out: '\S+/r\\xfe' is not UTF-8 \(byte 0xfe\): .+"),
    Case("session-unknown-keys-many", run_ann(), 2, ANN, "(top level)",
         r"Additional properties are not allowed \('k0', 'k1', .{300,400}…\(\d+ characters\)….{150,200} "
         r"were unexpected\)", write("ann/P01/session.toml",
                                      "".join(f"k{i} = 1\n" for i in range(20_000)) + MANIFEST_ANN)),
    Case("corrections-nested-tables-correct",
         ("correct", "{root}/seg/P01", "--out", "{root}/seg/out", *study_flag("correct"), "--task",
          "canonical", "--step", "0", "--action", "1"), 2, CORR, "canonical" + ".a" * 32,
         e("nested more than 32 levels deep (tables and arrays within each other; expected at most 32)"),
         steps(segmented,
               write("seg/P01/corrections.toml", ".".join(["canonical"] + ["a"] * 5000) + " = 1\n"))),
    # a command to run is the pipeline's own advice: kept whole however long its paths are
    Case("out-long-path-hint-detect", stage("detect", "later", out="{root}/" + "d" * 220), 2,
         "{root}/" + "d" * 220 + "/P01/canonical.mcap", None,
         r"missing: run `\S*pipeline\S* ingest \S+/P01 --out \S*" + "d" * 220 + "` first"),
    # ---- issue 17 cases end
    # issue 20: `pipeline query` reads what --allow names and writes nothing, even there
    Case("out-query-copy-into-an-allowed-folder", ("query", "copy (select * from summary) to "
         "'{root}/q/x.csv'", "--out", "{root}/q", "--allow", "{root}/q"), 2, None, "query",
         e("COPY is refused: only read-only statements run here (") + ".*" + e("); the output folder "
           "is read, never changed"), query_tables),
    Case("option-query-allow-missing", ("query", "select 1", "--out", "{root}/q", "--allow",
         "{root}/nope"), 2, "{root}/nope", "--allow",
         e("not found, or neither a regular file nor a folder"), query_tables),
    Case("out-query-read-outside-allowed", ("query", "select * from read_csv('{root}/notes.txt')",
         "--out", "{root}/q"), 2, None, "query", e("Permission Error: Cannot access file ") + ".*"
         + e(" - file system operations are disabled by configuration (files are read from ")
         + ".*" + e(" and what --allow names only)"), steps(query_tables, write("notes.txt", "x\n1\n"))),
    # ---------------------------------------------------------------- issue 20: every answer
    Case("questionnaire-renamed-columns", reproduce(), 2, Q, "row 1",
         e("columns do not match the study file's questionnaire mapping: missing Q10_1, Q20; "
           "unexpected Q10_01, similarity_task (declare each export column in study.toml: a rating, "
           "an explanation, an answer, identifying or administrative)"),
         survey_rename({"Q10_1": "Q10_01", "Q20": "similarity_task"})),
    Case("questionnaire-undeclared-column", run_ann(), 2, QS, "row 1",
         e("columns do not match the study file's questionnaire mapping: unexpected Email (declare each "
           "export column in study.toml: a rating, an explanation, an answer, identifying or "
           "administrative)"),
         survey_rename({"UserLanguage": "Email"})),
    Case("questionnaire-numeric-codes-unknown-code", reproduce(), 2, Q,
         "line 4, participant P01, column Q3", e("code 9 is none of the declared codes 1, 2, 3, 4"),
         survey_as_codes(4, "Q3", "9")),
    Case("questionnaire-numeric-codes-not-a-code", reproduce(), 2, Q,
         "line 4, participant P01, column Q3",
         e("expected a numeric code (1, 2, 3, 4: the export writes choices as codes), got 'Lots'"),
         survey_as_codes(4, "Q3", "Lots")),
    Case("questionnaire-numeric-codes-undeclared", reproduce(), 2, Q, "column Q3",
         e("choices written as numeric codes (Qualtrics' \"values\"), but the study file declares no "
           "codes for answer 'diy_assemblies': expected the export with choice text (\"labels\"), or "
           "codes in study.toml"),
         steps(survey_as_codes(), study_answer(2, codes=None))),
    Case("questionnaire-answer-not-a-choice", reproduce(), 2, Q, "line 4, participant P01, column Q3",
         e("expected one of 'None', '1-3 assemblies', '4-7 assemblies', 'More than 8 assemblies', "
           "got 'Lots'"), survey_cell(4, "Q3", "Lots")),
    Case("questionnaire-answer-off-scale", reproduce(), 2, Q, "line 5, participant P02, column Q20",
         e("answer 9 outside 1-7"), survey_cell(5, "Q20", "9")),
    Case("questionnaire-answer-missing", reproduce(), 2, Q, "column Q21",
         e("answer 'preference_similarity' is missing"), survey_drop("Q21")),
    Case("study-answer-name-without-task", reproduce(), 2, STUDY, "questionnaire.answers[6].name",
         e("'factor_physical_effort' answers task 'canonical': expected a name starting with "
           "'canonical_'"), study_answer(6, name="factor_physical_effort")),
    Case("study-answer-identifying-column", reproduce(), 2, STUDY, "questionnaire.answers[1].column",
         e("column 'RecipientEmail' is already the participant column, identifying or administrative"),
         study_answer(1, column="RecipientEmail")),
    Case("study-answer-codes-mismatch", reproduce(), 2, STUDY, "questionnaire.answers[2].codes",
         e("expected 4 distinct codes, one per choice"), study_answer(2, codes=[1, 2])),
    Case("corrections-overlap", stage("segment", "seg"), 2, CORR, "canonical[0].t_end",
         e("after corrections step 3 ('screw long bolt') would start at ") + r"\d+\.\d{3} s, "
         + e("before step 2 ('insert short wire') ends at 11.000 s: steps must not overlap"),
         write("seg/P01/corrections.toml", "[[canonical]]\nstep = 2\nt_end = 11.0\n")),
    # ---------------------------------------------------------------- calibrate
    Case("video-no-board-calibrate", ("calibrate", "{root}/sources/good.mp4", "--out", "{root}/camera.toml"),
         2, "{root}/sources/good.mp4", None,
         e("the ChArUco board (5x7 squares of 40 mm, 20 mm markers, DICT_6X6_250) was found in 0 of "
           "15 frames, and calibration needs at least 4")),
    Case("video-audio-only-calibrate", ("calibrate", "{root}/sources/audio.mp4", "--out", "{root}/c.toml"),
         2, "{root}/sources/audio.mp4", "container", e("no video stream found")),
    Case("video-text-file-calibrate", ("calibrate", "{root}/notes.txt", "--out", "{root}/c.toml"),
         2, "{root}/notes.txt", None, r"cannot read the video \(.+\)"),
    Case("out-exists-calibrate", ("calibrate", "{root}/sources/good.mp4", "--out", "{root}/notes.txt"),
         2, "{root}/notes.txt", None, e("exists: choose another --out, or --force to replace it")),
    Case("out-is-a-folder-calibrate", ("calibrate", "{root}/sources/good.mp4", "--out", "{root}/sources",
                                       "--force"),
         2, "{root}/sources", None, e("exists and is not a regular file: choose another --out")),
    Case("option-dictionary-unknown-calibrate", ("calibrate", "{root}/sources/good.mp4", "--out",
                                                 "{root}/c.toml", "--dictionary", "DICT_9X9"),
         2, None, "--dictionary", e("unknown ArUco dictionary 'DICT_9X9' (e.g. DICT_4X4_50, DICT_5X5_100, "
                                    "DICT_6X6_250)")),
]


# ------------------------------------------------------------------ running a case


def _state(path: Path) -> str:
    """A file's digest; a folder 'dir'; a symlink where it points; a FIFO, socket or device
    its kind only (opening a FIFO would wait for a writer)."""
    if path.is_symlink():
        return "link to " + os.readlink(path)
    if path.is_dir():
        return "dir"
    if not path.is_file():
        return "special"
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(root: Path) -> dict[str, str]:
    """Every file (content digest), folder ('dir'), symlink and special file below `root`."""
    return {str(p.relative_to(root)): _state(p) for p in root.rglob("*")}


def allowed(new: tuple[str, ...]) -> set[str]:
    """The expected new files and the folders that hold them."""
    out = set(new)
    for path in new:
        out.update(str(parent) for parent in Path(path).parents if str(parent) != ".")
    return out


def expected_line(case: Case, root: Path) -> str:
    parts = [re.escape(part.format(root=root)) for part in (case.file, case.where) if part]
    return ": ".join([*parts, case.what])


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=c.marks) for c in CASES])
def test_bad_input(case: Case, world: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                   monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "w"
    shutil.copytree(world, root)
    monkeypatch.setattr(cli.console, "width", 1000)  # the recording's line unwrapped, to compare it
    if case.setup is not None:
        case.setup(root)
    before = snapshot(root)
    monkeypatch.chdir(root)  # a relative default (out/, sessions/study.toml) stays inside

    code = main([arg.format(root=root) for arg in case.argv])
    captured = capsys.readouterr()

    assert "Traceback" not in captured.out + captured.err
    assert code == case.code, captured.out + captured.err
    line = expected_line(case, root)
    if case.code == 2:
        assert captured.err.endswith("\n") and captured.err.count("\n") == 1, captured.err
        assert re.fullmatch("error: " + line, captured.err.rstrip("\n")), (line, captured.err)
    else:  # the failed (or salvaged) recording's line, as printed (rich may wrap it)
        printed = " ".join((captured.out + captured.err).split())
        assert re.search(" ".join(line.split()), printed), (line, printed)
    after = snapshot(root)
    changed = sorted(p for p in before if after.get(p) != before[p])
    assert not changed, f"pre-existing files changed or removed: {changed}"
    stray = sorted(set(after) - set(before) - allowed(case.new))
    assert not stray, f"left behind: {stray}"
    assert all(p in after for p in case.new), f"missing outputs: {sorted(set(case.new) - set(after))}"


def test_the_matrix_is_broad() -> None:
    """At least 60 cases, over every kind of input the issue names."""
    assert len(CASES) >= 60 and len({c.id for c in CASES}) == len(CASES)
    kinds = {c.id.split("-")[0] for c in CASES}
    assert {"questionnaire", "published", "session", "study", "corrections", "video", "mcap",
            "detections", "option", "out"} <= kinds
    videos = {c.id for c in CASES if c.id.startswith("video-")}
    assert {"video-zero-bytes", "video-text-file", "video-truncated-index-at-end",
            "video-truncated-index-at-front", "video-corrupt-middle", "video-audio-only"} <= videos

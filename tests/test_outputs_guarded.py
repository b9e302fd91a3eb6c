"""Outputs are guarded: the pipeline replaces only what it made, every output-path OS error
is one line and exit 2, stale temporaries of dead runs are swept (only theirs), a failed
write is never taken for an up-to-date one, and atomic writes are durable and thread-safe.

Everything runs in-process except where a process
has to die (a SIGKILLed writer) or lose its capabilities (root ignores permissions).
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline import __version__
from pipeline.cli import main
from pipeline.io import atomic
from pipeline.io.atomic import atomic_path, staged_directory, write_text_atomic
from pipeline.io.layout import ANNOTATIONS_TOPIC, DETECTIONS_TOPIC, OUTPUT_MARKER
from pipeline.io.tables import write_table
from pipeline.jobs.catalog import FIGURES_DIR, STUDY_STATUS, STUDY_TABLES
from pipeline.simulate.study import simulate_study
from tests.builders import annotated_sessions
from tests.video_fixtures import write_video

ROOT = Path(__file__).resolve().parents[1]
HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())
SMALL_SIM = ["--width", "320", "--height", "240", "--fps", "5"]  # a session renders in ~2 s


def tree(folder: Path) -> dict[str, bytes]:
    """Every file below `folder` (hidden ones too), byte for byte."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def hidden(folder: Path) -> list[str]:
    """Dot-entries (temporaries, staging, retired folders) directly in `folder`."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def cli_error(capsys: pytest.CaptureFixture[str], *argv: object) -> str:
    """Run the CLI in-process: exit 2 and exactly one `error: ...` line, no traceback."""
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def umask() -> int:
    return int(re.search(r"Umask:\s+([0-7]+)", Path("/proc/self/status").read_text())[1], 8)


@pytest.fixture(scope="module")
def data(study, tmp_path_factory) -> Path:
    """A small synthetic study in the published layout (read only by the tests)."""
    folder = tmp_path_factory.mktemp("guard") / "data"
    simulate_study(study, folder, 3, seed=1)
    return folder


@pytest.fixture()
def own_data(data, tmp_path) -> Path:
    """A copy of `data` a test may watch being (wrongly) destroyed."""
    return Path(shutil.copytree(data, tmp_path / "data"))


def reproduce_argv(data: Path, out: Path) -> list[str]:
    return ["study", "reproduce", "--data", str(data), "--out", str(out), "--trials", "3",
            "--study", str(ROOT / "sessions" / "study.toml")]


WHOLE: dict[str, Callable[[Path, Path], list[str]]] = {
    "study reproduce": reproduce_argv,
    "simulate study": lambda data, out: ["simulate", "study", "--out", str(out), "--participants", "2"],
    "simulate session": lambda data, out: ["simulate", "session", "--out", str(out), *SMALL_SIM],
}


# --------------------------------------------------------------- 1. --out is never deleted whole


@pytest.mark.parametrize("command", WHOLE)
def test_a_folder_with_a_users_file_is_refused(command, data, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    err = cli_error(capsys, *WHOLE[command](data, out))
    assert f"{out}: --out:" in err and "notes.txt" in err and "not written by the pipeline" in err
    assert tree(out) == {"notes.txt": b"my notes"} and hidden(tmp_path) == []


@pytest.mark.parametrize("command", WHOLE)
def test_a_regular_file_as_out_is_an_error(command, data, tmp_path, capsys):
    out = tmp_path / "results"
    out.write_text("a file, not a folder")
    err = cli_error(capsys, *WHOLE[command](data, out))
    assert "is a file, not a folder" in err
    assert out.is_file() and out.read_text() == "a file, not a folder" and hidden(tmp_path) == []


def test_out_equal_to_or_above_an_input_is_refused(own_data, tmp_path, capsys, monkeypatch):
    before = tree(own_data)
    for out in (own_data, tmp_path):
        err = cli_error(capsys, *reproduce_argv(own_data, out))
        assert ("is the input" if out == own_data else "contains the input") in err and str(own_data) in err
    monkeypatch.chdir(tmp_path)  # the current directory holds the inputs
    err = cli_error(capsys, *reproduce_argv(Path("data"), Path(".")))
    assert "contains the input" in err or "current directory" in err
    assert tree(own_data) == before and sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_the_study_declaration_is_an_input(tmp_path, capsys):
    """`simulate study --out S --study S/study.toml` would replace the study declaration."""
    folder = tmp_path / "decl"
    folder.mkdir()
    shutil.copy(ROOT / "sessions" / "study.toml", folder / "study.toml")
    before = tree(folder)
    err = cli_error(capsys, "simulate", "study", "--out", folder, "--study", folder / "study.toml")
    assert "contains the input" in err and "study.toml" in err
    assert tree(folder) == before


def test_replaced_folders_are_marked_and_keep_normal_permissions(data, tmp_path):
    out = tmp_path / "out"
    assert main(reproduce_argv(data, out)) == 0
    marker = json.loads((out / OUTPUT_MARKER).read_text())
    assert marker["package"] == "assembly-pipeline" and marker["version"] == __version__
    assert marker["command"] == "study reproduce"
    tables = {f"{t}.parquet" for t in STUDY_TABLES}
    assert tables <= set(marker["files"]) and all(
        f in tables or f.startswith(f"{FIGURES_DIR}/") for f in marker["files"])
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~umask()  # not mkdtemp's 0700
    out.chmod(0o750)
    assert main(reproduce_argv(data, out)) == 0  # its own marked folder: replaced
    assert stat.S_IMODE(out.stat().st_mode) == 0o750
    assert sorted(p.name for p in out.iterdir()) == sorted([OUTPUT_MARKER, FIGURES_DIR,
                                                            *(f"{t}.parquet" for t in STUDY_TABLES)])
    assert hidden(tmp_path) == []


def test_an_empty_folder_is_used(data, tmp_path):
    out = tmp_path / "out"
    out.mkdir(mode=0o755)
    assert main(reproduce_argv(data, out)) == 0
    assert (out / "weights.parquet").is_file() and stat.S_IMODE(out.stat().st_mode) == 0o755


def test_older_outputs_without_a_marker_are_refused(data, tmp_path, capsys):
    """The record is the only authority. Files with the pipeline's
    provenance but no record (as an earlier version left them) are refused, not replaced."""
    out = tmp_path / "out"
    assert main(reproduce_argv(data, out)) == 0
    (out / OUTPUT_MARKER).unlink()  # as an earlier version left it
    before = tree(out)
    capsys.readouterr()
    err = cli_error(capsys, *reproduce_argv(data, out))
    assert f"{out}: --out: holds demonstrations.parquet" in err and "made by `study reproduce`" in err
    assert "older version" in err and tree(out) == before and hidden(tmp_path) == []


def test_a_listed_file_rewritten_without_its_record_is_refused(data, tmp_path, capsys):
    """A listed table rewritten after the record (provenance and
    all) is no longer the command's; a later stage that rewrites one records it (review
    --study: tests/test_ownership.py)."""
    out = tmp_path / "out"
    assert main(reproduce_argv(data, out)) == 0
    old = pd.read_parquet(out / "summary.parquet")
    write_table(old.head(1), "summary", out / "summary.parquet",
                provenance={"package": "assembly-pipeline", "version": __version__, "stage": "later"})
    before = tree(out)
    capsys.readouterr()
    err = cli_error(capsys, *reproduce_argv(data, out))
    assert "summary.parquet (changed since the pipeline wrote it)" in err and tree(out) == before


def test_a_marked_folder_with_a_foreign_or_changed_file_is_refused(study, tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "study", "--out", str(out), "--participants", "2"]) == 0
    (out / "extra.txt").write_text("mine")
    err = cli_error(capsys, "simulate", "study", "--out", out, "--participants", "2")
    assert "extra.txt" in err
    (out / "extra.txt").unlink()
    edited = (out / "survey_data.csv").read_text().replace("192.0.2.1", "192.0.2.99")
    (out / "survey_data.csv").write_text(edited)  # a user's edit of a file the simulator wrote
    err = cli_error(capsys, "simulate", "study", "--out", out, "--participants", "2")
    assert "survey_data.csv" in err and "changed" in err
    assert (out / "survey_data.csv").read_text() == edited
    (out / "survey_data.csv").unlink()
    assert main(["simulate", "study", "--out", str(out), "--participants", "2"]) == 0


def test_failed_reproduce_keeps_the_previous_output_and_its_marker(own_data, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(reproduce_argv(own_data, out)) == 0
    before = tree(out)
    (own_data / "complex_demos.csv").write_text("not,a,demo\n")
    cli_error(capsys, *reproduce_argv(own_data, out))
    assert tree(out) == before and hidden(tmp_path) == []


@pytest.fixture()
def annotated(study, tmp_path) -> Path:
    """Two annotated sessions (CSV demonstrations, no video) below tmp_path/sessions."""
    annotated_sessions(study, tmp_path, 2, seed=4, export="export")
    return tmp_path / "sessions"


def test_study_run_guards_its_study_folder_and_run_keeps_other_files(annotated, tmp_path, capsys):
    out = tmp_path / "out"
    (out / "P01").mkdir(parents=True)
    (out / "notes.txt").write_text("beside the outputs")
    (out / "P01" / "notes.txt").write_text("beside P01's outputs")
    argv = ["study", "run", str(annotated), "--out", str(out), "--trials", "3"]
    assert main(argv) == 0
    assert (out / "study" / OUTPUT_MARKER).is_file()
    assert main(argv) == 0  # its own folder, status.parquet recorded too: replaced
    assert sorted(p.name for p in (out / "study").iterdir()) == sorted(
        [OUTPUT_MARKER, FIGURES_DIR, "study.rrd", *(f"{t}.parquet" for t in (*STUDY_TABLES, STUDY_STATUS))])
    (out / "study" / "draft.md").write_text("my analysis")
    weights = (out / "P01" / "weights.parquet").stat()
    capsys.readouterr()
    err = cli_error(capsys, *argv)
    assert "draft.md" in err and str(out / "study") in err
    assert (out / "study" / "draft.md").read_text() == "my analysis"
    after = (out / "P01" / "weights.parquet").stat()
    assert (after.st_ino, after.st_mtime_ns) == (weights.st_ino, weights.st_mtime_ns)  # refused first
    assert main(["run", str(annotated / "P02"), "--out", str(out), "--trials", "3"]) == 0
    assert (out / "notes.txt").read_text() == "beside the outputs"
    assert (out / "P01" / "notes.txt").read_text() == "beside P01's outputs"
    assert (out / "P02" / "weights.parquet").is_file()


def test_study_run_refuses_a_study_folder_that_holds_its_sessions(annotated, tmp_path, capsys):
    """A sessions folder named `study` and `--out` its parent: OUT/study is the sessions."""
    sessions = annotated.rename(tmp_path / "study")
    before = tree(sessions)
    err = cli_error(capsys, "study", "run", sessions, "--out", tmp_path)
    assert f"{sessions}: --out: is the input {sessions}" in err
    assert tree(sessions) == before and not (tmp_path / "P01").exists()


# --------------------------------------------------------------- 10. simulate session --out


def test_simulate_session_refuses_a_folder_it_did_not_make_unless_forced(tmp_path, capsys):
    folder = tmp_path / "P01"
    folder.mkdir()
    own = b'participant = "P01"  # the lab\'s own\n'
    (folder / "session.toml").write_bytes(own)
    (folder / "notes.txt").write_text("keep me")
    err = cli_error(capsys, "simulate", "session", "--out", folder, *SMALL_SIM)
    assert "session.toml" in err and "--force" in err
    assert tree(folder) == {"notes.txt": b"keep me", "session.toml": own}
    assert main(["simulate", "session", "--out", str(folder), *SMALL_SIM, "--force"]) == 0
    assert "[simulated]" in (folder / "session.toml").read_text()
    assert (folder / "notes.txt").read_text() == "keep me"  # --force overwrites only its own files
    assert (folder / OUTPUT_MARKER).is_file()
    (folder / "notes.txt").unlink()
    first = tree(folder)
    assert main(["simulate", "session", "--out", str(folder), *SMALL_SIM]) == 0  # its own: replaced
    assert tree(folder) == first and hidden(tmp_path) == []


# --------------------------------------------------------------- 5. OS errors on output paths

CHILD = textwrap.dedent("""
    import contextlib, io, json, sys, traceback
    from pathlib import Path
    locked = Path(sys.argv[1])
    try:
        (locked / "probe").write_text("x")
    except PermissionError:
        pass
    else:
        print(json.dumps("writable"))
        sys.exit(0)
    from pipeline.cli import main
    results = []
    for argv in json.loads(sys.argv[2]):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = main(argv)
            except BaseException:
                code, err = "raised", io.StringIO(traceback.format_exc())
        results.append([argv, code, err.getvalue()])
    print(json.dumps(results))
""")


def video_session(folder: Path) -> Path:
    folder.mkdir(parents=True)
    write_video(folder / "canonical.mp4", frames=10)
    (folder / "session.toml").write_text('participant = "P01"\n[recordings.canonical]\n'
                                         'video = "canonical.mp4"\n')
    return folder


def test_unwritable_out_is_one_line_and_exit_2(data, tmp_path):
    """Under a process without the capabilities that let root ignore permissions."""
    if shutil.which("setpriv") is None:
        pytest.fail("setpriv (util-linux) is needed to drop root's capabilities")
    session = video_session(tmp_path / "session")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    own = tmp_path / "own"  # a read-only output of its own in a writable folder: still replaced
    assert main(reproduce_argv(data, own)) == 0
    own.chmod(0o555)
    cases = [
        ["run", str(session), "--out", str(locked / "out")],
        ["run", str(session), "--out", str(locked)],
        ["ingest", str(session), "--out", str(locked / "out")],
        reproduce_argv(data, locked / "out"),
        reproduce_argv(data, locked / "deeper" / "out"),
        ["simulate", "study", "--out", str(locked / "out"), "--participants", "2"],
        ["simulate", "session", "--out", str(locked / "out"), *SMALL_SIM],
        reproduce_argv(data, own),
    ]
    try:
        child = subprocess.run(
            ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner", "--inh-caps=-all",
             sys.executable, "-c", CHILD, str(locked), json.dumps(cases)],
            capture_output=True, text=True, cwd=ROOT, timeout=300,
            env={**os.environ, "PYTHONPATH": str(ROOT), "CI": "1"})
    finally:
        locked.chmod(0o755)
    assert child.returncode == 0, child.stderr
    results = json.loads(child.stdout)
    assert results != "writable", "dropping capabilities did not make the folder unwritable"
    *failing, (_, replaced, err) = results
    assert replaced == 0 and err == "", err
    assert stat.S_IMODE(own.stat().st_mode) == 0o555 and (own / OUTPUT_MARKER).is_file()
    own.chmod(0o755)
    for argv, code, err in failing:
        assert code == 2, (argv, err)
        line = err.strip()
        assert line.startswith("error: ") and "\n" not in line and "Traceback" not in line, (argv, err)
        assert str(locked) in line and "Permission denied" in line, (argv, line)
    assert list(locked.iterdir()) == [] and hidden(tmp_path) == []


def test_disk_full_is_one_line_and_leaves_the_old_output(data, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert main(reproduce_argv(data, out)) == 0
    before = tree(out)
    real = pq.write_table
    calls = []

    def fills_up(table, where, *args, **kwargs):
        calls.append(where)
        if len(calls) == 5:  # participants, ratings, explanations, demonstrations, weights
            raise OSError(errno.ENOSPC, "Error writing bytes to file. Detail: [errno 28] No space left "
                          "on device")
        return real(table, where, *args, **kwargs)

    monkeypatch.setattr(pq, "write_table", fills_up)
    err = cli_error(capsys, *reproduce_argv(data, out))
    assert "No space left on device" in err and "weights.parquet" in err
    assert tree(out) == before and hidden(tmp_path) == []


def test_an_out_below_a_regular_file_is_one_line(data, tmp_path, capsys):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    session = video_session(tmp_path / "session")
    for argv in (reproduce_argv(data, blocker / "out"), ["ingest", str(session), "--out", str(blocker)],
                 ["simulate", "study", "--out", str(blocker / "out"), "--participants", "2"]):
        err = cli_error(capsys, *argv)
        assert str(blocker) in err and ("Not a directory" in err or "is a file" in err), err
    assert blocker.read_text() == "a file" and hidden(tmp_path) == []


# --------------------------------------------------------------- 7. stale temporaries are swept


def dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def test_temporary_names_carry_host_and_process(tmp_path):
    with atomic_path(tmp_path / "a.parquet") as tmp:
        assert tmp.name.startswith(f".a.parquet.tmp-{HOST}-{os.getpid()}-")
    with staged_directory(tmp_path / "out", command="test") as staging:
        assert staging.name.startswith(f".out.staging-{HOST}-{os.getpid()}-")


def test_a_write_sweeps_only_stale_temporaries_of_its_target(tmp_path):
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        dead, live = dead_pid(), sleeper.pid
        names = {
            "dead": f".actual.mcap.tmp-{HOST}-{dead}-abcd1234.tmp",
            "live": f".actual.mcap.tmp-{HOST}-{live}-abcd1234.tmp",
            "other host": f".actual.mcap.tmp-elsewhere-{dead}-abcd1234.tmp",
            "other target": f".canonical.mcap.tmp-{HOST}-{dead}-abcd1234.tmp",
            "unknown": ".actual.mcap.k3j4h5.tmp",  # an old-style name: whose it is cannot be known
        }
        for name in names.values():
            (tmp_path / name).write_text("partial")
        write_text_atomic(tmp_path / "actual.mcap", "new")
        left = {p.name for p in tmp_path.iterdir()}
        assert names["dead"] not in left
        assert left == {"actual.mcap", *(n for k, n in names.items() if k != "dead")}
    finally:
        sleeper.kill()
        sleeper.wait()


def test_staging_sweeps_stale_staging_and_retired_folders(tmp_path):
    dead = dead_pid()
    stale_staging = tmp_path / f".out.staging-{HOST}-{dead}-abcd1234"
    stale_staging.mkdir()
    (stale_staging / "weights.parquet").write_text("half")
    other = tmp_path / f".out.staging-elsewhere-{dead}-abcd1234"
    other.mkdir()
    with staged_directory(tmp_path / "out", command="test") as staging:
        (staging / "a.txt").write_text("a")
    assert not stale_staging.exists() and other.is_dir()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [OUTPUT_MARKER, "a.txt"]


def test_a_killed_swap_is_rolled_back(tmp_path):
    """Killed between moving the old folder aside and moving the new one in: the next stage
    start puts the old folder back (it was complete), then replaces it as usual."""
    dead = dead_pid()
    retired = tmp_path / f".out.old-{HOST}-{dead}-abcd1234"
    with staged_directory(tmp_path / "out", command="test") as staging:
        (staging / "a.txt").write_text("old")
    (tmp_path / "out").rename(retired)
    with staged_directory(tmp_path / "out", command="test") as staging:
        assert (tmp_path / "out" / "a.txt").read_text() == "old"
        (staging / "a.txt").write_text("new")
    assert (tmp_path / "out" / "a.txt").read_text() == "new" and hidden(tmp_path) == []


KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    from pipeline.io.atomic import atomic_path
    with atomic_path(sys.argv[1]) as tmp:
        tmp.write_bytes(b"half a table")
        os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_killed_writers_temporary_is_swept_by_the_next_write(tmp_path):
    target = tmp_path / "P01" / "weights.parquet"
    child = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(target)], cwd=ROOT,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert child.returncode == -signal.SIGKILL
    (stale,) = hidden(target.parent)
    assert stale.startswith(f".weights.parquet.tmp-{HOST}-")
    write_text_atomic(target, "whole")
    assert [p.name for p in target.parent.iterdir()] == ["weights.parquet"]


# --------------------------------------------------------------- 12. a failed write is not up to date


def test_a_failed_mcap_rewrite_leaves_segment_to_be_redone(study, tmp_path, monkeypatch):
    from pipeline.io.layout import SEGMENTS_TOPIC
    from pipeline.io.mcap_rewrite import topics
    from pipeline.io.provenance import provenance
    from pipeline.jobs import ingest_session, segment_session
    from pipeline.model.session import load_session
    from pipeline.segment import stage as segment_stage
    from tests.builders import canonical_script

    session = load_session(video_session(tmp_path / "session"), study)
    out = tmp_path / "out"
    (ingested,) = ingest_session(session, out)
    detections = out / "P01" / "canonical.detections.parquet"
    write_table(canonical_script()[0].detections(), "detections", detections,
                provenance=provenance({"recording": (ingested.output, "x")}, {}, "detect"))

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(segment_stage, "rewrite_mcap", disk_full)
    with pytest.raises(OSError):
        segment_session(study, session, out)
    monkeypatch.undo()
    (outcome,) = segment_session(study, session, out)
    assert outcome.status == "written"
    assert SEGMENTS_TOPIC in topics(out / "P01" / "canonical.mcap")
    (again,) = segment_session(study, session, out)
    assert again.status == "up to date"


def test_a_failed_detect_quality_write_leaves_detect_to_be_redone(study, tmp_path, monkeypatch):
    """detect.json is written before detections.parquet, the file the up-to-date check reads.
    (The detector and its MCAP writer are stand-ins: this is about the order of the commits.)"""
    from types import SimpleNamespace

    from pipeline.jobs import detect_session, ingest_session
    from pipeline.jobs import stages as jobs_stages
    from pipeline.model.session import load_session
    from tests.builders import canonical_script

    session = load_session(video_session(tmp_path / "session"), study)
    out = tmp_path / "out"
    ingest_session(session, out)
    detections = canonical_script()[0].detections()
    quality = {"frames": 10, "rejected": {}, "accepted": int(detections.accepted.sum()),
               "detections": len(detections)}
    result = SimpleNamespace(detections=detections, homographies=[], close=lambda: None, quality=quality)
    monkeypatch.setattr(jobs_stages, "detect_recording", lambda *args, **kwargs: result)
    monkeypatch.setattr(jobs_stages, "write_detections", lambda mcap, result, target, provenance, workers=1:
                        write_table(result.detections, "detections", target, provenance=provenance))
    # the stand-in writes no MCAP channels: the up-to-date check's channel test is stood in too
    monkeypatch.setattr(jobs_stages, "mcap_topics", lambda mcap: {DETECTIONS_TOPIC, ANNOTATIONS_TOPIC})
    from pipeline.jobs import catalog as jobs_catalog  # it writes the quality report

    real = jobs_catalog.write_text_atomic

    def disk_full(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(jobs_catalog, "write_text_atomic", disk_full)
    with pytest.raises(OSError):
        detect_session(study, session, out)
    monkeypatch.setattr(jobs_catalog, "write_text_atomic", real)
    (outcome,) = detect_session(study, session, out)
    assert outcome.status == "written" and (out / "P01" / "canonical.detect.json").is_file()
    (again,) = detect_session(study, session, out)
    assert again.status == "up to date"


def test_transfer_tables_are_staged_as_a_set(annotated, tmp_path, monkeypatch, capsys):
    from pipeline.io import tables

    out = tmp_path / "out"
    argv = ["run", str(annotated / "P01"), "--out", str(out), "--trials", "3"]
    assert main(argv) == 0
    before = {t: (out / "P01" / f"{t}.parquet").read_bytes() for t in STUDY_TABLES}
    real = tables.pq.write_table
    written = []

    def fails_on_the_fourth(table, where, *args, **kwargs):
        written.append(where)
        if len(written) == 4:
            raise RuntimeError("a bug in the writer")
        return real(table, where, *args, **kwargs)

    monkeypatch.setattr(tables.pq, "write_table", fails_on_the_fourth)
    with pytest.raises(RuntimeError):
        main([*argv[:-1], "4"])  # other parameters: every table would change
    assert {t: (out / "P01" / f"{t}.parquet").read_bytes() for t in STUDY_TABLES} == before
    assert hidden(out / "P01") == []


# --------------------------------------------------------------- 16. durable, thread-safe atomic_path


def test_atomic_path_leaves_the_process_umask_alone(tmp_path, monkeypatch):
    expected = 0o666 & ~umask()

    def no_umask(*args):
        raise AssertionError("os.umask changes the mask of every thread of the process")

    monkeypatch.setattr(os, "umask", no_umask)
    write_text_atomic(tmp_path / "a.txt", "x")
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == expected


def test_atomic_path_syncs_the_file_then_renames_then_syncs_the_folder(tmp_path, monkeypatch):
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst, **kwargs):
        events.append(("replace", str(dst)))
        return real_replace(src, dst, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "a.txt"
    with atomic_path(target) as tmp:
        tmp.write_text("durable")
        written = str(tmp)
    assert events == [("fsync", written), ("replace", str(target)), ("fsync", str(tmp_path))]


def test_concurrent_atomic_writes_get_the_same_mode(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    def write(k: int) -> int:
        write_text_atomic(tmp_path / f"{k}.txt", str(k))
        return stat.S_IMODE((tmp_path / f"{k}.txt").stat().st_mode)

    with ThreadPoolExecutor(8) as pool:
        modes = set(pool.map(write, range(64)))
    assert modes == {0o666 & ~umask()} and atomic.current_umask() == umask()

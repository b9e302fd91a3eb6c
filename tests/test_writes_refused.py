"""Writes only where they may.

- the atomic writers refuse a symlink, FIFO, socket or device at a target, and leave it (and
  every other target of the set) as it was;
- `pipeline query --csv/--parquet`: `-` is standard output (`--parquet -` not to a terminal,
  checked on a real pty), a pipe closed by its reader stops quietly; an export replaces only
  its own earlier export (Parquet: its key-value metadata; CSV: the record beside it of the
  bytes it wrote) unless `--force`.

The bad-input matrix (tests/test_bad_inputs.py, `# ---- issue 17: writes`) runs the refusals
through the CLI; these are the cases it cannot express.
"""

from __future__ import annotations

import contextlib
import json
import os
import pty
import socket
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.cli import main
from pipeline.io.atomic import atomic_files, write_text_atomic
from pipeline.model.errors import OutputError
from pipeline.report import exports

ROOT = Path(__file__).resolve().parents[1]
SQL = "select * from summary order by participant"


@pytest.fixture
def out(tmp_path: Path) -> Path:
    """A folder `pipeline query` reads: one study table at its top level."""
    folder = tmp_path / "out"
    folder.mkdir()
    pd.DataFrame({"participant": ["P01", "P02"], "accuracy": [0.5, 0.75]}).to_parquet(
        folder / "summary.parquet")
    return folder


@contextlib.contextmanager
def special(kind: str, path: Path, victim: Path) -> Iterator[None]:
    if kind == "symlink":
        path.symlink_to(victim)
        yield
    elif kind == "FIFO":
        os.mkfifo(path)
        yield
    elif kind == "socket":
        with socket.socket(socket.AF_UNIX) as sock:
            sock.bind(str(path))
            yield
    else:  # a character device: this one is /dev/null's (root makes it; the suite runs as root)
        os.mknod(path, stat.S_IFCHR | 0o600, os.makedev(1, 3))
        yield


@pytest.mark.parametrize("kind", ["symlink", "FIFO", "socket", "device"])
def test_atomic_writers_refuse_a_special_target_and_leave_everything(kind, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("someone else's\n")
    first, target = tmp_path / "first.json", tmp_path / "target.json"
    first.write_text("old\n")
    with special(kind, target, victim):
        mode = target.lstat().st_mode
        with pytest.raises(OutputError, match=f"^{target}: is a {kind}, not a regular file: refusing"):
            write_text_atomic(target, "new\n")
        with pytest.raises(OutputError), atomic_files([first, target]) as (tmp_first, tmp_target):
            tmp_first.write_text("new\n")
            tmp_target.write_text("new\n")
        assert target.lstat().st_mode == mode
        assert first.read_text() == "old\n" and victim.read_text() == "someone else's\n"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["first.json", "target.json", "victim.txt"]


def test_a_link_that_appears_while_writing_is_refused_at_the_rename(tmp_path):
    target, victim = tmp_path / "t.json", tmp_path / "victim.txt"
    victim.write_text("kept\n")
    with pytest.raises(OutputError, match="is a symlink"), atomic_files([target]) as (tmp,):
        tmp.write_text("new\n")
        target.symlink_to(victim)
    assert target.is_symlink() and victim.read_text() == "kept\n"


def test_an_export_replaces_its_own_earlier_export(out, tmp_path, capsys):
    csv, parquet = tmp_path / "rows.csv", tmp_path / "rows.parquet"
    for _ in range(2):  # the second run replaces the first's files without --force
        assert main(["query", SQL, "--out", str(out), "--csv", str(csv)]) == 0
        assert main(["query", "select participant from summary", "--out", str(out),
                     "--parquet", str(parquet)]) == 0
    capsys.readouterr()
    assert pd.read_csv(csv).participant.tolist() == ["P01", "P02"]
    record = json.loads(exports.record_path(csv).read_text())
    assert record["command"] == "pipeline query" and record["sql"] == SQL
    assert record["size"] == csv.stat().st_size
    metadata = json.loads(pq.read_metadata(parquet).metadata[exports.PARQUET_KEY])
    assert metadata["command"] == "pipeline query" and metadata["out"] == str(out.resolve())
    # an earlier export of the other format is one of its own too
    assert main(["query", SQL, "--out", str(out), "--csv", str(parquet)]) == 0


def test_an_edited_export_or_a_foreign_file_needs_force(out, tmp_path, capsys):
    csv, mine = tmp_path / "rows.csv", tmp_path / "mine.parquet"
    assert main(["query", SQL, "--out", str(out), "--csv", str(csv)]) == 0
    csv.write_text(csv.read_text() + '"P99",1.0\n')  # the user's rows now
    pd.DataFrame({"x": [1]}).to_parquet(mine)  # a Parquet file without the export's key
    capsys.readouterr()
    for target, flag in ((csv, "--csv"), (mine, "--parquet")):
        before = target.read_bytes()
        assert main(["query", SQL, "--out", str(out), flag, str(target)]) == 2
        err = capsys.readouterr().err
        assert err == (f"error: {target}: exists and is not an earlier export of `pipeline query`: "
                       "left as it was (pass --force to replace it, or choose another path)\n")
        assert target.read_bytes() == before
        assert main(["query", SQL, "--out", str(out), flag, str(target), "--force"]) == 0
        assert len(pd.read_csv(target) if flag == "--csv" else pd.read_parquet(target)) == 2


def test_a_special_file_at_the_record_is_refused(out, tmp_path, capsys):
    csv, victim = tmp_path / "rows.csv", tmp_path / "victim.txt"
    victim.write_text("kept\n")
    exports.record_path(csv).symlink_to(victim)
    assert main(["query", SQL, "--out", str(out), "--csv", str(csv)]) == 2
    assert "is a symlink, not a regular file" in capsys.readouterr().err
    assert not csv.exists() and exports.record_path(csv).is_symlink() and victim.read_text() == "kept\n"


def test_csv_to_standard_output(out, tmp_path, capsys):
    assert main(["query", SQL, "--out", str(out), "--csv", "-"]) == 0
    captured = capsys.readouterr()
    assert captured.out == '"participant","accuracy"\n"P01",0.5\n"P02",0.75\n'
    assert captured.err == "2 rows written to standard output\n"
    assert not (Path.cwd() / "-").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def _cli(*argv: str, stdout: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", *argv], stdout=stdout,
                            stderr=subprocess.PIPE, cwd=ROOT, env={**os.environ, "CI": "1"})


def test_parquet_to_standard_output_a_pipe_yes_a_terminal_no(out):
    run = _cli("query", SQL, "--out", str(out), "--parquet", "-", stdout=subprocess.PIPE)
    data, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    table = pq.read_table(pa.BufferReader(data))
    assert table.column("participant").to_pylist() == ["P01", "P02"]
    assert err.decode() == "2 rows written to standard output\n"

    leader, follower = pty.openpty()
    try:
        run = _cli("query", SQL, "--out", str(out), "--parquet", "-", stdout=follower)
        os.close(follower)
        _, err = run.communicate(timeout=120)
        os.set_blocking(leader, False)
        with contextlib.suppress(OSError):  # EIO or EAGAIN: nothing was written to the terminal
            assert os.read(leader, 4096) == b""
    finally:
        os.close(leader)
    assert run.returncode == 2
    assert err.decode() == ("error: --parquet -: standard output is a terminal, not a place for Parquet's "
                            "binary data: redirect it (> rows.parquet) or give a file name\n")


def test_a_reader_that_stops_early_ends_the_export_quietly(out):
    run = _cli("query", "select * from range(2000000)", "--out", str(out), "--csv", "-",
               stdout=subprocess.PIPE)
    assert run.stdout is not None
    assert run.stdout.readline() == b'"range"\n'
    run.stdout.close()  # `| head -1`
    assert run.stderr is not None
    err = run.stderr.read()
    assert run.wait(timeout=120) == 141 and err == b""

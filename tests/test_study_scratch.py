"""`study run` with the LocalCluster it starts writes nothing outside --out.

Dask's scratch space and lock files go to OUT/.scratch/<run>/ (pipeline/io/scratch.py), not to
the shared temp folder, where another user's symlink `dask-scratch-space/global.lock` would
have Dask truncate the file it points at. The folder is removed after the run; one left by a
killed run is swept by the next.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.io.atomic import HOST
from tests.builders import annotated_sessions


@pytest.fixture(scope="module")
def sessions(study, tmp_path_factory) -> Path:
    """Three participants with hand-annotated demonstrations: no video, a cheap study."""
    root = tmp_path_factory.mktemp("scratch-study")
    annotated_sessions(study, root, 3, seed=4)
    return root


def _dead_pid() -> int:
    """A pid no process has now (a killed run's)."""
    pid = 4_000_000
    while True:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return pid
        except PermissionError:
            pass
        pid -= 1


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def test_study_run_writes_nothing_outside_out(sessions, tmp_path, monkeypatch):
    # Another user's trap in the shared temp folder: Dask used to open this lock O_TRUNC.
    shared_tmp = tmp_path / "tmp"
    (shared_tmp / "dask-scratch-space").mkdir(parents=True)
    victim = tmp_path / "victim.txt"
    victim.write_text("someone else's file\n")
    (shared_tmp / "dask-scratch-space" / "global.lock").symlink_to(victim)
    before = _files(shared_tmp)
    monkeypatch.setenv("TMPDIR", str(shared_tmp))  # for the worker processes
    monkeypatch.setattr(tempfile, "tempdir", str(shared_tmp))  # for this one (read once)
    monkeypatch.setenv("CI", "1")

    # A killed run's scratch folder (its pid is gone), holding a link that must not be followed.
    out = tmp_path / "out"
    stale = out / ".scratch" / f"study-{HOST}-{_dead_pid()}-abc123"
    (stale / "dask-scratch-space").mkdir(parents=True)
    (stale / "dask-scratch-space" / "global.lock").symlink_to(victim)
    (stale / "victim-dir").symlink_to(tmp_path / "tmp", target_is_directory=True)

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["study", "run", str(sessions / "sessions"), "--out", str(out), "--trials", "2",
                     "--workers", "1"])
    assert code == 0, printed.getvalue()
    assert "local cluster" in printed.getvalue()
    assert victim.read_text() == "someone else's file\n"
    assert _files(shared_tmp) == before  # the trap untouched, nothing added
    assert not (out / ".scratch").exists()  # this run's removed, the killed run's swept
    assert (out / "study" / "status.parquet").is_file()


def test_the_sweep_removes_only_dead_runs_of_this_host(tmp_path):
    from pipeline.io.scratch import SCRATCH_DIR, run_scratch, sweep_scratch
    from pipeline.model.errors import OutputError

    scratch = tmp_path / "out" / SCRATCH_DIR
    dead = scratch / f"study-{HOST}-{_dead_pid()}-x1"
    live = scratch / f"study-{HOST}-{os.getpid()}-x2"   # a run still going
    other = scratch / f"study-elsewhere-{_dead_pid()}-x3"  # another host's: its pid means nothing here
    for folder in (dead, live, other):
        folder.mkdir(parents=True)
    (dead / "link").symlink_to(tmp_path / "keep", target_is_directory=True)
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "file").write_text("kept\n")
    assert sweep_scratch(tmp_path / "out") == [dead]
    assert sorted(p.name for p in scratch.iterdir()) == sorted([live.name, other.name])
    assert (tmp_path / "keep" / "file").read_text() == "kept\n"
    with run_scratch(tmp_path / "out") as mine:
        assert mine.parent == scratch and mine.is_dir() and (mine.stat().st_mode & 0o777) == 0o700
    assert not mine.exists() and live.is_dir()  # the other runs' folders stay, and so does .scratch

    (tmp_path / "elsewhere").mkdir()
    linked = tmp_path / "linked"
    (linked / SCRATCH_DIR).parent.mkdir()
    (linked / SCRATCH_DIR).symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    with pytest.raises(OutputError, match="is a symlink, not a folder"), run_scratch(linked):
        pass
    assert (linked / SCRATCH_DIR).is_symlink() and not any((tmp_path / "elsewhere").iterdir())

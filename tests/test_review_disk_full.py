"""`pipeline review` on a full disk: the recording cannot be written.

Rerun writes the `.rrd` from a thread of its own, which stops on the OS error and leaves the
SDK to raise `RuntimeError: File-writer thread shut down prematurely` (and its Rust logger to
print three lines of its own), or, now and then, to wait forever in its flush or disconnect.
The user is promised an output error instead: exit 2, one line naming `review.rrd` and the
OS's reason, no traceback, nothing else on stderr, the inputs byte-identical and no
temporary left.

Two real ways a write fails, each in a `pipeline` process of its own: a tmpfs mounted just
big enough for the inputs (ENOSPC, as root: the suite runs as root, see the brief's setpriv
tests), and RLIMIT_FSIZE (EFBIG, for anyone).
"""

from __future__ import annotations

import hashlib
import os
import resource
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from pipeline.ingest import ingest_recording
from tests.helpers import ROOT
from tests.video_fixtures import write_video

ONE_LINE = "error: {rrd}: cannot write: {reason} (check that --out is a folder you can write to, on a " \
           "disk with free space)\n"


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A session with one ingested recording: what `review` reads, ~140 KB."""
    root = tmp_path_factory.mktemp("disk-full")
    folder = root / "P01"
    folder.mkdir()
    write_video(folder / "canonical.mp4", frames=15)
    (folder / "session.toml").write_text('participant = "P01"\n[recordings.canonical]\n'
                                         'video = "canonical.mp4"\n')
    ingest_recording(folder / "canonical.mp4", root / "out" / "P01" / "canonical.mcap",
                     participant="P01", task="canonical")
    return folder


def tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))}


def review(session: Path, out: Path, **popen: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "review", str(session), "--out", str(out),
                           "--study-toml", str(ROOT / "sessions" / "study.toml")],
                          capture_output=True, text=True, timeout=300, cwd=out.parent,
                          env={**os.environ, "CI": "1"}, **popen)


def check(result: subprocess.CompletedProcess[str], out: Path, before: dict[str, str], reason: str) -> None:
    assert "Traceback" not in result.stdout + result.stderr, result.stderr
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr == ONE_LINE.format(rrd=out / "P01" / "review.rrd", reason=reason)
    assert "ERROR" not in result.stdout and "WARN" not in result.stdout, result.stdout
    assert tree(out) == before  # the MCAP as it was, no review.rrd, no temporary


def test_a_full_disk_is_one_output_error(session: Path, tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    mcap = session.parent / "out" / "P01" / "canonical.mcap"
    size_k = mcap.stat().st_size // 1024 + 24  # the input, and far less than its recording
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_k}k", "tmpfs", str(disk)], check=True)
    try:
        out = disk / "out"
        (out / "P01").mkdir(parents=True)
        shutil.copy(mcap, out / "P01" / "canonical.mcap")
        before = tree(out)
        check(review(session, out), out, before, "No space left on device")
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_a_file_size_limit_is_one_output_error(session: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(session.parent / "out", out)
    before = tree(out)

    def limit() -> None:  # in the child: every file it writes stops at 64 KiB
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 16, 1 << 16))

    check(review(session, out, preexec_fn=limit), out, before, "File too large")


class _Stream:
    """A RecordingStream whose flush times out `timeouts` times, writing `grow` bytes to the
    file each time, then succeeds (`timeouts=None`: never does), and whose disconnect waits
    until `released` is set."""

    def __init__(self, path: Path, *, timeouts: int | None, grow: int) -> None:
        self.path, self.timeouts, self.grow, self.calls = path, timeouts, grow, 0
        self.released = threading.Event()

    def flush(self, *, timeout_sec: float) -> None:
        self.calls += 1
        if self.timeouts is not None and self.calls > self.timeouts:
            return
        with self.path.open("ab") as handle:
            handle.write(bytes(self.grow))
        raise RuntimeError("Flush timed out - not all log messages were sent")

    def disconnect(self) -> None:
        self.released.wait()


def test_a_flush_that_never_ends_while_nothing_is_written_is_the_writers_failure(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Rerun's flush and disconnect could wait forever once its file writer had died (`review`
    hung 300 s under RLIMIT_FSIZE on a loaded machine): a file that stops growing ends the
    flush with an error, and a disconnect that does not return is left behind."""
    from pipeline.review import recording

    monkeypatch.setattr(recording, "FLUSH_SLICE_S", 0.01)
    monkeypatch.setattr(recording, "FLUSH_STALL_S", 0.2)
    monkeypatch.setattr(recording, "CLOSE_WAIT_S", 0.2)
    path = tmp_path / "review.rrd"
    path.write_bytes(b"x")
    stuck = _Stream(path, timeouts=None, grow=0)
    with pytest.raises(RuntimeError, match="wrote nothing"):
        recording.flush_written(stuck, path)
    assert stuck.calls >= 2
    unregistered = []
    monkeypatch.setattr(recording.rr, "unregister_shutdown", lambda: unregistered.append(True))
    recording._close_abandoned(stuck)   # returns although the disconnect still waits
    assert stuck in recording._ABANDONED and unregistered == [True]   # Rerun's at-exit wait too
    stuck.released.set()


def test_a_slow_flush_that_keeps_writing_is_waited_for(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.review import recording

    monkeypatch.setattr(recording, "FLUSH_SLICE_S", 0.01)
    monkeypatch.setattr(recording, "FLUSH_STALL_S", 0.0)   # any slice without a byte would fail
    path = tmp_path / "review.rrd"
    slow = _Stream(path, timeouts=5, grow=10)
    recording.flush_written(slow, path)
    assert slow.calls == 6 and path.stat().st_size == 50

"""`pipeline review` on a full disk: the recording cannot be written.

Rerun writes the `.rrd` from a thread of its own, which stops on the OS error and leaves the
SDK to raise `RuntimeError: File-writer thread shut down prematurely` (and its Rust logger to
print three lines of its own). The user is promised an output error instead: exit 2, one line
naming `review.rrd` and the OS's reason, no traceback, nothing else on stderr, the inputs
byte-identical and no temporary left.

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

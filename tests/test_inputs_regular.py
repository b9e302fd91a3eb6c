"""Only regular files are read: a FIFO, socket or device given as an input
is refused at once (one line, exit 2), never read; a FIFO would block a reader forever and
/dev/zero never ends. Every test here is guarded, so that a regression fails instead of
hanging: a command runs in a subprocess with a timeout, a call in a thread joined with one
(and a FIFO's blocked reader is released)."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from pipeline.io.provenance import sha256_file
from pipeline.model import inputs
from pipeline.model.errors import InputError
from tests.helpers import ROOT
from tests.video_fixtures import write_video

PROMPTLY_S = 20  # generous under load: the refusal itself is a stat
STUDY_TOML = ROOT / "sessions" / "study.toml"


def release(fifo: Path) -> None:
    """Let a reader blocked on `fifo` go (an empty read), if there is one."""
    with contextlib.suppress(OSError):  # ENXIO: no reader
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))


def promptly(call: Callable[[], Any], fifo: Path | None = None) -> Any:
    """call()'s result or exception, or a failure if it is still running after PROMPTLY_S."""
    outcome: dict[str, Any] = {}

    def run() -> None:
        try:
            outcome["value"] = call()
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            outcome["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(PROMPTLY_S)
    if thread.is_alive():
        if fifo is not None:
            release(fifo)
        pytest.fail(f"still running after {PROMPTLY_S} s: blocked on a non-regular file")
    if "error" in outcome:
        raise outcome["error"]
    return outcome.get("value")


def cli(*args: object) -> subprocess.CompletedProcess[str]:
    """`pipeline ARGS` in a subprocess, killed if it does not return promptly."""
    try:
        return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True,
                              text=True, timeout=PROMPTLY_S + 30, env={**os.environ, "CI": "1"})
    except subprocess.TimeoutExpired:
        pytest.fail("the command hung on a non-regular input")


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    path = tmp_path / "input.fifo"
    os.mkfifo(path)
    return path


def test_hashing_a_fifo_is_refused_at_once(fifo):
    with pytest.raises(InputError) as caught:
        promptly(lambda: sha256_file(fifo), fifo)
    assert str(caught.value) == f"{fifo}: not a regular file (a FIFO)"


def test_a_fifo_swapped_in_after_the_check_does_not_block_either(fifo, monkeypatch):
    """Between the stat and the open a path can change: the open never waits for a writer
    (O_NONBLOCK) and what was opened is checked again."""
    monkeypatch.setattr(inputs, "require_regular", lambda *a, **k: None)  # the check saw a file
    with pytest.raises(InputError, match=r"not a regular file \(a FIFO\)"):
        promptly(lambda: inputs.read_regular(fifo), fifo)


def test_a_socket_is_named_as_one(tmp_path):
    path = tmp_path / "input.sock"
    with socket.socket(socket.AF_UNIX) as server:
        server.bind(str(path))
        with pytest.raises(InputError, match=r"not a regular file \(a socket\)$"):
            promptly(lambda: inputs.read_regular(path))


def test_ingesting_a_fifo_directly_is_refused_at_once(fifo, tmp_path):
    from pipeline.ingest import ingest_recording

    out = tmp_path / "out" / "canonical.mcap"
    with pytest.raises(InputError, match=r"not a regular file \(a FIFO\)$"):
        promptly(lambda: ingest_recording(fifo, out, participant="P01", task="canonical"), fifo)
    assert not out.parent.exists() or not any(out.parent.iterdir())


def session(folder: Path, video: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "session.toml").write_text(f'participant = "P01"\n[recordings.canonical]\nvideo = "{video}"\n')
    return folder


def one_error_line(done: subprocess.CompletedProcess[str]) -> str:
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and done.stderr.count("\n") == 1, done.stderr
    return done.stderr.rstrip("\n")


def test_dev_zero_as_a_video_exits_2_at_once(tmp_path):
    """A device that never ends: refused without reading a byte (the command is killed if not)."""
    folder = session(tmp_path / "P01", "/dev/zero")
    done = cli("ingest", folder, "--out", tmp_path / "out", "--study", STUDY_TOML)
    assert one_error_line(done) == (f"error: {folder / 'session.toml'}: recordings.canonical.video: "
                                    "not a regular file (a character device): /dev/zero")
    assert not (tmp_path / "out" / "P01").exists()


# The matrix (tests/test_bad_inputs.py, "issue 17: inputs") runs the other FIFO inputs in-process.
@pytest.mark.parametrize("name", ["canonical.mp4"])
def test_a_fifo_input_exits_2_at_once_from_the_command_line(tmp_path, name):
    folder = session(tmp_path / "P01", "canonical.mp4")
    shutil.copy(STUDY_TOML, tmp_path / "study.toml")
    write_video(folder / "canonical.mp4", frames=5)
    target = tmp_path / "study.toml" if name == "study.toml" else folder / name
    target.unlink()
    os.mkfifo(target)
    done = cli("ingest", folder, "--out", tmp_path / "out", "--study", tmp_path / "study.toml")
    line = one_error_line(done)
    if name == "canonical.mp4":
        assert line == (f"error: {folder / 'session.toml'}: recordings.canonical.video: "
                        f"not a regular file (a FIFO): {target}")
    else:
        assert line == f"error: {target}: not a regular file (a FIFO)"
    assert target.exists() and not target.is_file()  # left as it was
    assert not (tmp_path / "out" / "P01").exists()


def test_a_symlink_to_a_regular_file_is_still_read(tmp_path):
    """Refusing what is not a regular file follows links: a linked video is a video."""
    from pipeline.ingest import ingest_recording

    real = write_video(tmp_path / "real.mp4", frames=6)
    link = tmp_path / "canonical.mp4"
    link.symlink_to(real)
    result = promptly(lambda: ingest_recording(link, tmp_path / "canonical.mcap", participant="P01",
                                               task="canonical"))
    assert result.frames == 6

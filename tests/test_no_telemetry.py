"""Rerun's usage data stays off without the user setting anything: a `pipeline review` (the SDK in
our process) and a `pipeline review --serve` (Rerun's own server process) connect nowhere but
loopback, under `strace -f`, with CI unset; PIPELINE_RERUN_ANALYTICS=1 opts in."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from pipeline.review.viewer import ANALYTICS_OPT_IN, rerun_env
from tests.builders import system_tool

PIPELINE = Path(sys.executable).parent / "pipeline"
# connect(3, {sa_family=AF_INET, sin_port=htons(443), sin_addr=inet_addr("1.2.3.4")}, 16)
INET = re.compile(r'connect\(\d+, \{sa_family=AF_INET6?, .*?'
                  r'(?:inet_addr\("([^"]+)"\)|inet_pton\(AF_INET6, "([^"]+)")')


def _strace() -> str:
    return system_tool("strace", "`strace`")


def _user_env(home: Path) -> dict[str, str]:
    """A user's environment: no CI (the suite sets it), a HOME of its own (where Rerun would keep
    its analytics config, were its analytics started)."""
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "XDG_CONFIG_HOME", "XDG_DATA_HOME")}
    return {**env, "HOME": str(home)}


def _addresses(trace: Path) -> list[str]:
    return [a or b for a, b in INET.findall(trace.read_text())]


@pytest.fixture(scope="module")
def ingested(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("telemetry")
    session, out = root / "P01", root / "out"
    env = {**os.environ, "CI": "1"}
    for argv in (["simulate", "session", "--out", session, "--width", "320", "--height", "180", "--fps", "4"],
                 ["ingest", session, "--out", out]):
        done = subprocess.run([PIPELINE, *map(str, argv)], env=env, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr
    return session, out


def test_review_connects_nowhere_but_loopback(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    strace = _strace()
    session, out = ingested
    trace = tmp_path / "trace"
    done = subprocess.run([strace, "-f", "-qq", "-e", "trace=connect", "-o", str(trace), str(PIPELINE),
                           "review", str(session), "--out", str(out)], env=_user_env(tmp_path),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "review written" in done.stdout and (out / "P01" / "review.rrd").is_file()
    assert trace.is_file() and all(a in ("127.0.0.1", "::1") for a in _addresses(trace)), _addresses(trace)
    assert not (tmp_path / ".config" / "rerun").exists()  # Rerun's analytics never started


def test_served_review_connects_nowhere_but_loopback(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    strace = _strace()
    session, out = ingested
    if not (out / "P01" / "review.rrd").is_file():
        subprocess.run([PIPELINE, "review", session, "--out", out], env={**os.environ, "CI": "1"}, check=True,
                       capture_output=True, timeout=300)
    trace = tmp_path / "trace"
    tracer = subprocess.Popen([strace, "-f", "-qq", "-e", "trace=connect", "-o", str(trace), str(PIPELINE),
                               "review", str(session), "--out", str(out), "--serve"], env=_user_env(tmp_path),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert tracer.stdout is not None
        lines = []
        deadline = time.monotonic() + 120
        while not any("serving " in line for line in lines):
            line = tracer.stdout.readline()
            assert line and time.monotonic() < deadline, "".join(lines)
            lines.append(line)
        served = psutil.Process(tracer.pid).children()  # the pipeline, under strace
        # Rerun's process served the viewer app only while it was read, and is gone: one process serves
        assert served[0].children(recursive=True) == []
        assert "CI" not in served[0].environ()  # Rerun's switch went to Rerun's process only
        os.kill(served[0].pid, signal.SIGTERM)
        assert tracer.wait(timeout=60) == 0, tracer.stdout.read()
    finally:
        if tracer.poll() is None:
            tracer.kill()
            tracer.wait()
    assert all(a in ("127.0.0.1", "::1") for a in _addresses(trace)), _addresses(trace)
    assert _addresses(trace)  # the trace saw connections: the app read from Rerun's port, on loopback
    assert not (tmp_path / ".config" / "rerun").exists()


def test_a_user_can_opt_in(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CI", raising=False)
    assert rerun_env()["CI"] == "1"
    monkeypatch.setenv(ANALYTICS_OPT_IN, "1")
    assert "CI" not in rerun_env()

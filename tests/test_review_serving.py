"""`pipeline review --serve` serves the review to its user only.

Nothing is served without the per-serve secret in the printed URL and a `Host` of this
server; no other port is open (Rerun's own ports check neither). Another local user
(`nobody`, via setpriv) tries every listening port of the serve's process tree without the
secret and gets nothing; malformed requests get an HTTP error, never a traceback.
"""

from __future__ import annotations

import os

os.environ["CI"] = "1"  # Rerun sends anonymous usage data unless CI is set: before importing it

import contextlib
import hashlib
import json
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import rerun as rr

from pipeline.cli import main
from pipeline.review import viewer
from tests.procs import alive, descendants, listening, needs_proc

ROOT = Path(__file__).resolve().parents[1]
PARTICIPANT = "P01"
SETPRIV = ("setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups")


@pytest.fixture(autouse=True)
def _no_telemetry(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "1")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small .rrd (what is in it does not matter to serving it)."""
    path = tmp_path_factory.mktemp("rrd") / "review.rrd"
    stream = rr.RecordingStream("pipeline_serving_test")
    stream.save(str(path))
    for step in range(50):
        stream.set_time("step", sequence=step)
        stream.log("value", rr.Scalars([float(step)]))
    stream.flush()
    del stream
    assert path.read_bytes().startswith(b"RRF2")
    return path


@pytest.fixture
def private_session(recording: Path, tmp_path: Path) -> tuple[Path, Path]:
    """SESSION and OUT inside a folder only its owner may enter (mode 0700)."""
    private = tmp_path / "private"
    session = private / "sessions" / PARTICIPANT
    session.mkdir(parents=True)
    (session / "session.toml").write_text(
        f'participant = "{PARTICIPANT}"\n[recordings.canonical]\nvideo = "canonical.mp4"\n')
    out = private / "out"
    (out / PARTICIPANT).mkdir(parents=True)
    shutil.copy2(recording, out / PARTICIPANT / "review.rrd")
    private.chmod(0o700)
    return session, out


class Serving:
    """`pipeline review SESSION --out OUT --serve` running; its stdout and stderr kept apart."""

    def __init__(self, session: Path, out: Path) -> None:
        command = [sys.executable, "-m", "pipeline.cli", "review", str(session), "--out", str(out),
                   "--serve"]
        env = {**os.environ, "CI": "1", "PYTHONPATH": str(ROOT)}
        self.process = subprocess.Popen(command, cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, start_new_session=True)
        self.out: queue.Queue[str] = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._drain, args=(self.process.stdout, self.out.put), daemon=True).start()
        self._err_reader = threading.Thread(target=self._drain, args=(self.process.stderr, self.err.append),
                                            daemon=True)
        self._err_reader.start()
        self.printed: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with contextlib.suppress(queue.Empty):
                line = self.out.get(timeout=0.5)
                self.printed.append(line)
                if "127.0.0.1 only: " in line:
                    self.url = line.split("only: ", 1)[1].split()[0]
                    break
            if self.process.poll() is not None and self.out.empty():
                break
        else:
            self.stop()
        assert hasattr(self, "url"), "no URL printed: " + "".join(self.printed) + "".join(self.err)
        parts = urlsplit(self.url)
        self.port = parts.port
        self.secret = parts.path.strip("/")
        self.data_url = f"http://127.0.0.1:{self.port}/{self.secret}/review.rrd"  # what the page fetches

    @staticmethod
    def _drain(stream: object, put: object) -> None:
        for line in stream:  # type: ignore[attr-defined]
            put(line)  # type: ignore[operator]

    def stop(self) -> int:
        """SIGTERM, as a service manager would; the exit code (everything read after)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        code = self.process.wait(timeout=30)
        self._err_reader.join(timeout=10)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, signal.SIGKILL)
        return code


@pytest.fixture
def serving(private_session: tuple[Path, Path]) -> Iterator[Serving]:
    served = Serving(*private_session)
    yield served
    served.stop()


def exchange(port: int, request: bytes, timeout: float = 20.0) -> bytes:
    """Send raw bytes to 127.0.0.1:port; everything it answers until it closes."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as connection:
        connection.sendall(request)
        with contextlib.suppress(OSError):
            connection.shutdown(socket.SHUT_WR)
        chunks = []
        while chunk := connection.recv(1 << 16):
            chunks.append(chunk)
    return b"".join(chunks)


def status(answer: bytes) -> int | None:
    """The status code; where the request's version is unusable, http.server answers the
    HTTP/0.9 way (no status line, an error page that names the code)."""
    match = re.match(rb"HTTP/1\.[01] (\d{3}) ", answer) or re.search(rb"Error code: (\d{3})\b", answer)
    return int(match.group(1)) if match else None


def get(port: int, target: str, host: str | None) -> bytes:
    head = f"GET {target} HTTP/1.1\r\n" + (f"Host: {host}\r\n" if host is not None else "")
    return exchange(port, (head + "Connection: close\r\n\r\n").encode())


# --------------------------------------------------------------------------- another local user

# Runs as `nobody` with only the standard library (no project, no venv needed); reads its
# instructions as JSON on stdin and prints what it got as JSON.
NOBODY_CLIENT = r'''
import hashlib, json, re, socket, sys

job = json.load(sys.stdin)

def exchange(port, request):
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=20) as c:
            c.sendall(request)
            chunks = []
            while True:
                chunk = c.recv(1 << 16)
                if not chunk:
                    break
                chunks.append(chunk)
    except OSError as exc:
        return {"refused": type(exc).__name__}
    answer = b"".join(chunks)
    head, _, body = answer.partition(b"\r\n\r\n")
    code = re.match(rb"HTTP/1\.[01] (\d{3}) ", answer) or re.search(rb"Error code: (\d{3})\b", answer)
    return {"status": int(code.group(1)) if code else None, "has_rrd": b"RRF2" in answer,
            "status_line": head.split(b"\r\n")[0].decode("latin-1"),
            "body_sha256": hashlib.sha256(body).hexdigest(), "body_head": body[:200].decode("latin-1")}

def get(port, target):
    return exchange(port, f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"
                    .encode())

try:
    open(job["rrd"], "rb").read(4)
    direct = "read"
except OSError as exc:
    direct = type(exc).__name__
without = {}
for port in job["ports"]:
    for target in job["targets"]:
        without[f"{port} GET {target}"] = get(port, target)
    # what a gRPC client (Rerun's ReadMessages) would open with: the HTTP/2 preface
    preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
    without[f"{port} h2"] = exchange(port, preface)
with_secret = {"page": get(job["page_port"], job["page"]), "rrd": get(job["page_port"], job["data"])}
print(json.dumps({"uid": __import__("os").getuid(), "direct": direct, "without": without,
                  "with": with_secret}))
'''


def nobody_python() -> str:
    """An interpreter user `nobody` can run (the venv's may live under /root)."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("acting as another user needs root and setpriv")
    for candidate in (sys.executable, "/usr/bin/python3", shutil.which("python3")):
        if candidate and subprocess.run([*SETPRIV, candidate, "-c", "pass"], capture_output=True,
                                        timeout=30).returncode == 0:
            return candidate
    raise AssertionError("user nobody can run no Python interpreter here")


@needs_proc
def test_another_user_gets_nothing_without_the_secret(serving: Serving, private_session: tuple[Path, Path]
                                                      ) -> None:
    python = nobody_python()
    rrd = private_session[1] / PARTICIPANT / "review.rrd"
    tree = [serving.process.pid, *descendants(serving.process.pid)]
    ports = sorted({int(address.rsplit(":", 1)[1]) for address in listening(tree)})
    # One port, ours (no Rerun gRPC or web port stays open), and no process besides the command.
    assert ports == [serving.port] and tree == [serving.process.pid], (ports, tree)
    name = rrd.name
    # No secret, a guessed one, one a character short or long, or one in the wrong place.
    targets = ["/", "/index.html", f"/{name}", f"/{PARTICIPANT}/{name}", "/re_viewer_bg.wasm",
               f"/{'A' * len(serving.secret)}/{name}", f"/{serving.secret[:-1]}/{name}",
               f"/{serving.secret}x/{name}", f"/{name}?{serving.secret}", f"/x/../{serving.secret}/{name}"]
    job = {"ports": ports, "targets": targets, "rrd": str(rrd), "page_port": serving.port,
           "page": urlsplit(serving.url).path + "?" + urlsplit(serving.url).query,
           "data": urlsplit(serving.data_url).path}
    done = subprocess.run([*SETPRIV, python, "-c", NOBODY_CLIENT], input=json.dumps(job), text=True,
                          capture_output=True, timeout=120, cwd="/")
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert seen["uid"] != 0
    assert seen["direct"] == "PermissionError"  # the folder is the owner's: the file itself is closed
    for attempt, answer in seen["without"].items():
        assert not answer.get("has_rrd"), attempt
        assert "refused" in answer or answer["status"] in (400, 403, 404, 421, 505), (attempt, answer)
        body = answer.get("body_head", "")
        assert "RRF2" not in body and "re_viewer" not in body, attempt
    # With the secret the page and the recording are there (the secret is the only key).
    assert seen["with"]["page"]["status_line"].startswith("HTTP/1.0 200"), seen["with"]["page"]
    assert "re_viewer.js" in get(serving.port, job["page"], f"127.0.0.1:{serving.port}").decode("latin-1")
    assert seen["with"]["rrd"]["status_line"].startswith("HTTP/1.0 200")
    assert seen["with"]["rrd"]["body_sha256"] == hashlib.sha256(rrd.read_bytes()).hexdigest()
    assert serving.stop() == 0
    assert "Traceback" not in "".join(serving.err)


# --------------------------------------------------------------------------- Host


@needs_proc
def test_only_a_host_of_this_server_is_answered(serving: Serving) -> None:
    """A page on rebind.evil.example whose name now resolves to 127.0.0.1 (DNS rebinding)
    sends its own Host: refused, even with the secret."""
    port, page, data = serving.port, f"/{serving.secret}/", urlsplit(serving.data_url).path
    for host in ("rebind.evil.example", f"rebind.evil.example:{port}", "127.0.0.1", "localhost",
                 f"127.0.0.1:{port + 1}", f"127.0.0.2:{port}", f"[::1]:{port}",
                 f"127.0.0.1:{port}.evil.example", "", None):
        for target in (page, data):
            answer = get(port, target, host)
            assert status(answer) == 421, (host, target, answer[:200])
            assert b"RRF2" not in answer and b"re_viewer" not in answer
    two = exchange(port, f"GET {data} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nHost: rebind.evil.example\r\n"
                   "Connection: close\r\n\r\n".encode())
    assert status(two) == 421 and b"RRF2" not in two
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LocalHost:{port}"):
        assert status(get(port, page, host)) == 200, host
        assert get(port, data, host).split(b"\r\n\r\n", 1)[1].startswith(b"RRF2"), host
    assert serving.stop() == 0
    assert "Traceback" not in "".join(serving.err)


# --------------------------------------------------------------------------- malformed requests


@needs_proc
def test_malformed_requests_get_an_error_never_a_traceback(serving: Serving) -> None:
    port, secret = serving.port, serving.secret
    host = f"Host: 127.0.0.1:{port}\r\n"
    requests = {
        "GET *": f"GET * HTTP/1.1\r\n{host}\r\n",
        "OPTIONS *": f"OPTIONS * HTTP/1.1\r\n{host}\r\n",
        "absolute form": f"GET http://127.0.0.1:{port}/{secret}/ HTTP/1.1\r\n{host}\r\n",
        "no slash": f"GET {secret}/ HTTP/1.1\r\n{host}\r\n",
        "HTTP/2 preface": "PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n",
        "not HTTP": "HELLO\r\n\r\n",
        "bad version": f"GET /{secret}/ HTTP/9.9\r\n{host}\r\n",
        "POST": f"POST /{secret}/ HTTP/1.1\r\n{host}Content-Length: 3\r\n\r\nabc",
        "PUT the rrd": f"PUT /{secret}/review.rrd HTTP/1.1\r\n{host}Content-Length: 0\r\n\r\n",
        "bad header": f"GET /{secret}/ HTTP/1.1\r\n{host}this is no header\r\n\r\n",
        "traversal": f"GET /{secret}/../../../../etc/passwd HTTP/1.1\r\n{host}\r\n",
        "encoded traversal": f"GET /{secret}/%2e%2e%2f%2e%2e%2fetc%2fpasswd HTTP/1.1\r\n{host}\r\n",
        "NUL and bad escapes": f"GET /{secret}/%00%ff%zz HTTP/1.1\r\n{host}\r\n",
        "huge line": f"GET /{'a' * 70_000} HTTP/1.1\r\n{host}\r\n",
        "huge header": f"GET /{secret}/ HTTP/1.1\r\n{host}X: {'b' * 70_000}\r\n\r\n",
    }
    raw = {"non-UTF-8 path": b"GET /\xff\xfe\x80/review.rrd HTTP/1.1\r\n" + host.encode() + b"\r\n",
           "non-UTF-8 secret": (f"GET /{secret[:-1]}".encode() + b"\xe9/ HTTP/1.1\r\n" + host.encode()
                                + b"\r\n")}
    answers = {name: exchange(port, text.encode("latin-1")) for name, text in requests.items()}
    answers |= {name: exchange(port, data) for name, data in raw.items()}
    for name, answer in answers.items():
        code = status(answer)
        assert code is not None and 400 <= code < 600, (name, answer[:200])
        assert b"RRF2" not in answer and b"root:" not in answer, name
    assert status(exchange(port, b"\r\n")) in (None, 400)  # an empty request: closed, or an error
    assert status(get(port, f"/{secret}/", f"127.0.0.1:{port}")) == 200  # still serving
    assert serving.stop() == 0
    log = "".join(serving.err)
    assert "Traceback" not in log and "Error" not in log, log


def test_an_unforeseen_failure_is_one_line_in_the_log(recording: Path,
                                                      capfd: pytest.CaptureFixture[str]) -> None:
    """Whatever goes wrong inside a request is one line in the log, not a traceback."""
    broken = {"index.html": viewer.AppFile("text/html", b"<html><head></head></html>"),
              "re_viewer.js": viewer.AppFile("text/javascript", None)}  # type: ignore[arg-type]
    server = viewer.start_page_server(broken, recording, secret="s3cret")
    try:
        port = server.server_address[1]
        get(port, "/s3cret/re_viewer.js", f"127.0.0.1:{port}")
        deadline = time.monotonic() + 20
        err = ""
        while "review page server:" not in err and time.monotonic() < deadline:
            time.sleep(0.05)
            err += capfd.readouterr().err
    finally:
        server.shutdown()
        server.server_close()
    line = r"review page server: a request from 127\.0\.0\.1 failed \(TypeError: .+\)\n"
    assert re.fullmatch(line, err), err


# --------------------------------------------------------------------------- the short-lived Rerun process


READ_APP_BLOCKED = r'''
import time
from pipeline.review import viewer
def held(origin):
    print("reading the viewer app from", origin, flush=True)
    time.sleep(600)
viewer._read_app = held
viewer.viewer_app()
'''


@needs_proc
def test_the_rerun_process_serves_only_the_app_briefly_and_dies_with_the_command() -> None:
    """While the app is read, Rerun's process has one loopback port (no gRPC server), its
    usage data off and no secret on its command line; a `kill -9` of the command ends it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CI", None)  # the command sets it for Rerun itself
    process = subprocess.Popen([sys.executable, "-c", READ_APP_BLOCKED], cwd=ROOT, env=env, text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        line = process.stdout.readline()  # type: ignore[union-attr]
        assert "reading the viewer app from http://127.0.0.1:" in line, line
        app_port = int(line.rsplit(":", 1)[1])
        [rerun] = descendants(process.pid)
        assert [int(a.rsplit(":", 1)[1]) for a in listening([rerun])] == [app_port]
        assert all(a.startswith("127.0.0.1:") for a in listening([rerun]))
        environ = Path(f"/proc/{rerun}/environ").read_bytes().split(b"\0")
        assert b"CI=1" in environ
        argv = Path(f"/proc/{rerun}/cmdline").read_bytes().split(b"\0")
        assert b"--serve-web" in argv and b"--port" not in argv and b"--serve-grpc" not in argv
        assert any(a.startswith(b"http://127.0.0.1:") for a in argv)  # a URL: no gRPC server
        process.kill()  # SIGKILL: no handler runs; the kernel tells Rerun (PR_SET_PDEATHSIG)
        process.wait(timeout=10)
        deadline = time.monotonic() + 10
        while alive(rerun) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(rerun)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)


# --------------------------------------------------------------------------- what is not a recording


def test_a_fifo_is_refused_at_once_not_waited_on(private_session: tuple[Path, Path],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    session, out = private_session
    rrd = out / PARTICIPANT / "review.rrd"
    rrd.unlink()
    os.mkfifo(rrd)
    assert main(["review", str(session), "--out", str(out), "--serve"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {rrd}: not a regular file (a folder, FIFO or device is not served)\n"

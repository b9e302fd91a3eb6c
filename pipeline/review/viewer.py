"""Viewer processes: the native viewer (`--open`) and the web viewer served on loopback (`--serve`).

`serve` starts Rerun's own server (`rerun --serve-web`: the viewer's files over HTTP and the
recording over gRPC, both bound to 127.0.0.1) and, in front of it, a small page server on
127.0.0.1 that hands out Rerun's page with three changes, so that nothing the browser does
leaves loopback:

- the Google Fonts links are removed (the viewer draws its own fonts);
- a script wraps `window.fetch` before the viewer loads: a request to any host other than
  127.0.0.1 / localhost is answered locally with 403 and never sent. Rerun 0.41's web viewer
  has no switch for its usage data (`CI` only reaches the native processes): it posts events
  to https://tel.rerun.io/api/pog (PostHog) and asks https://api.github.com for the latest
  release; both stop here;
- a Content-Security-Policy header limits everything else the page may load to loopback.

Every other file is passed through from Rerun's server. The `rerun` processes get `CI=1`,
which turns the native CLI's usage data off. Stop the server with `ServedViewer.stop()` (or
use it as a context manager); `serve_until_stopped` serves until Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

from pipeline.io.processes import HELD_SIGNALS, die_with_parent_preexec, handlers_set
from pipeline.model.errors import InputError

LOOPBACK = "127.0.0.1"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
PASSED_HEADERS = ("content-type", "content-length", "content-encoding", "rerun-final-length",
                  "last-modified", "etag")
_CHUNK = 1 << 20

# Runs before the viewer: requests to anything but loopback are answered here, never sent.
FETCH_GUARD = """<script>
/* pipeline review: this page talks to 127.0.0.1 / localhost only (see pipeline/review/viewer.py) */
(() => {
  const loopback = new Set(["127.0.0.1", "localhost", "[::1]"]);
  const send = window.fetch.bind(window);
  window.fetch = (input, init) => {
    const target = new URL(input instanceof Request ? input.url : String(input), window.location.href);
    if (target.protocol === "blob:" || target.protocol === "data:" || loopback.has(target.hostname)) {
      return send(input, init);
    }
    console.debug("pipeline review: not sent (loopback only): " + target.origin);
    return Promise.resolve(new Response(null, {status: 403, statusText: "loopback only"}));
  };
})();
</script>
"""
CSP = ("default-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob: data: "
       "http://127.0.0.1:* http://localhost:*")


# --------------------------------------------------------------------------- the rerun binary


def rerun_binary() -> str | None:
    """The `rerun` executable of the installed SDK (same version as the files it writes):
    the binary itself when the package ships it, else the wrapper beside this interpreter,
    else the one on PATH."""
    with contextlib.suppress(ImportError):
        import rerun_cli

        real = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
        if real.is_file():
            return str(real)
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else shutil.which("rerun")


# Set to 1 to let the `rerun` processes the pipeline starts send Rerun's usage data.
ANALYTICS_OPT_IN = "PIPELINE_RERUN_ANALYTICS"


def rerun_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of every `rerun` process we start, with its usage data off.

    Rerun 0.41's analytics read one switch from the environment, `CI` (and `FORCE_RERUN_ANALYTICS`
    to force them on); there is no variable of its own. So `CI=1` goes to the rerun processes only,
    where no other tool sees it, and never into the user's shell, this process or its other
    children; `rerun analytics disable` would write the user's config. The SDK in this process
    only writes .rrd files and starts no analytics (tests/test_no_telemetry.py). Opt in with
    PIPELINE_RERUN_ANALYTICS=1."""
    env = {**os.environ, **(extra or {})}
    if os.environ.get(ANALYTICS_OPT_IN) != "1":
        env["CI"] = "1"
    return env


def has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_viewer(path: Path, serve_command: str | None = None) -> str:
    """Spawn the native viewer on `path` if there is one and a display; else say how to open it."""
    binary = rerun_binary()
    if binary and has_display():
        process = subprocess.Popen([binary, "--bind", LOOPBACK, str(path)], stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   start_new_session=True, env=rerun_env())
        return f"opened {path} in the Rerun viewer (pid {process.pid})"
    from pipeline.report import hints  # commands that run as printed (the rerun beside this interpreter)

    reason = "no display (DISPLAY/WAYLAND_DISPLAY unset)" if binary else "no `rerun` binary found"
    serve_hint = serve_command or hints.command("pipeline", "review", "SESSION", "--serve")
    return (f"{reason}: open it with `{hints.command('rerun', '--bind', LOOPBACK, path)}` on a machine "
            f"with a display (set CI=1 to keep Rerun from sending usage data), or serve it to a browser "
            f"on this machine with `{serve_hint}` (127.0.0.1 only; nothing leaves the machine)")


def stale_inputs(output: Path, inputs: Iterable[Path]) -> list[Path]:
    """The inputs modified after `output` was written (missing inputs are not stale)."""
    made = Path(output).stat().st_mtime_ns
    return [p for p in inputs if Path(p).is_file() and Path(p).stat().st_mtime_ns > made]


# --------------------------------------------------------------------------- serving


@dataclass
class ServedViewer:
    """A web viewer serving one file on loopback; stop() it (or use it as a context manager)."""

    url: str
    process: subprocess.Popen[str]  # Rerun's server (its own process group)
    page: ThreadingHTTPServer | None = None
    rerun_url: str = ""  # Rerun's own page, behind ours

    def stop(self, timeout: float = 5.0) -> None:
        """Close the page server, then end the Rerun server's whole process group."""
        if self.page is not None:
            self.page.shutdown()
            self.page.server_close()
            self.page = None
        _signal_group(self.process, signal.SIGTERM)
        if not _wait_group(self.process, timeout):
            _signal_group(self.process, getattr(signal, "SIGKILL", signal.SIGTERM))
            _wait_group(self.process, timeout)

    def __enter__(self) -> ServedViewer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def serve(path: Path, *, port: int = 0, timeout: float = 30.0,
          env: dict[str, str] | None = None) -> ServedViewer:
    """Serve `path` to a browser on 127.0.0.1 only; returns once the URL is known.

    Port 0 picks a free port (for the page; Rerun's ports are always picked free). The caller
    owns the server: `stop()` it when done. It never writes: `path` is only read.
    """
    binary = rerun_binary()
    if binary is None:
        raise InputError(None, None, "no `rerun` binary found (install rerun-sdk)")
    if not Path(path).is_file():
        raise InputError(path, None, "recording not found")
    command = [binary, "--serve-web", "--bind", LOOPBACK, "--web-viewer-port", "0", "--port", "0",
               str(path)]
    # A new session, so stop() can end the whole group; and on Linux the server is told to
    # stop if this process dies without stopping it.
    process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=rerun_env(env),
                               start_new_session=True, preexec_fn=die_with_parent_preexec())
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=_drain, args=(process.stderr, lines), daemon=True).start()
    served = ServedViewer("", process)
    try:
        rerun_url = _wait_for_url(process, lines, timeout)
        upstream, grpc_port = _parse_rerun_url(rerun_url)
        page = _start_page(upstream, port)
        served.page, served.rerun_url = page, rerun_url
        grpc = quote(f"rerun+http://{LOOPBACK}:{grpc_port}/proxy", safe="")
        served.url = (f"http://{LOOPBACK}:{page.server_address[1]}/?url={grpc}"
                      "&hide_welcome_screen&persist=0&notebook=0")
    except BaseException:
        served.stop()
        raise
    return served


def serve_until_stopped(path: Path, *, on_ready: Callable[[ServedViewer], None]) -> str:
    """Serve `path` (as `serve`) until Ctrl-C, SIGTERM or SIGHUP, or until the server ends by
    itself; then stop it and every process it started. `on_ready` gets the served viewer once
    its URL is known (to print it).

    The signal handlers are in place before the server starts, so a signal sent as soon as the
    URL is out still stops it cleanly. Returns what happened. Call from the main thread
    (signal handlers live there)."""
    stop = threading.Event()
    caught: list[int] = []

    def handler(signum: int, _frame: Any) -> None:
        caught.append(signum)
        stop.set()

    with handlers_set(HELD_SIGNALS, handler), serve(path) as served:
        if not stop.is_set():
            on_ready(served)
        while not stop.is_set() and served.process.poll() is None:
            stop.wait(0.2)
        code = served.process.poll()
    if caught:
        return f"stopped ({signal.Signals(caught[0]).name})"
    return f"the Rerun server exited by itself (code {code})"


def _signal_group(process: subprocess.Popen[str], sig: int) -> None:
    """Signal the group `serve` created for this server (its pid is the group id)."""
    if hasattr(os, "killpg"):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, sig)
    else:
        process.send_signal(sig)


def _wait_group(process: subprocess.Popen[str], timeout: float) -> bool:
    """Wait until the server is reaped and no process of its group is left."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None and not _group_alive(process.pid):
            return True
        time.sleep(0.05)
    return False


def _group_alive(pgid: int) -> bool:
    if not hasattr(os, "killpg"):
        return False
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def _drain(stream: Any, lines: queue.Queue[str]) -> None:
    """Keep reading the server's log so its pipe never fills and blocks it."""
    for line in stream:
        lines.put(line)


def _wait_for_url(process: subprocess.Popen[str], lines: queue.Queue[str], timeout: float) -> str:
    marker = "connect at "
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.2)
        except queue.Empty:
            if process.poll() is not None:
                break
            continue
        seen.append(line)
        if marker in line:
            return line.split(marker, 1)[1].split()[0]
    tail = "".join(seen[-5:]).strip()
    raise InputError(None, None, f"the Rerun web viewer did not start within {timeout:.0f} s: {tail}")


def _parse_rerun_url(url: str) -> tuple[str, int]:
    """Rerun's page origin and its gRPC port, from the URL it prints
    (`http://127.0.0.1:W?url=rerun%2Bhttp%3A%2F%2Flocalhost%3AG%2Fproxy`)."""
    parts = urlsplit(url)
    match = re.search(r"%3A(\d+)%2Fproxy|:(\d+)/proxy", parts.query)
    if parts.hostname not in LOOPBACK_HOSTS or parts.port is None or match is None:
        raise InputError(None, None, f"unexpected URL from the Rerun server: {url}")
    return f"http://{LOOPBACK}:{parts.port}", int(match.group(1) or match.group(2))


# --------------------------------------------------------------------------- the page server


def loopback_page(html: str) -> str:
    """Rerun's page without external links, with the fetch guard before anything else runs."""
    html = re.sub(r"<link\b[^>]*\bhref=\"https?://(?!127\.0\.0\.1|localhost)[^\"]*\"[^>]*>", "", html,
                  flags=re.S)
    head = re.search(r"<head[^>]*>", html)
    at = head.end() if head else 0
    return html[:at] + "\n" + FETCH_GUARD + html[at:]


def _start_page(upstream: str, port: int) -> ThreadingHTTPServer:
    with urllib.request.urlopen(f"{upstream}/", timeout=10) as response:
        page = loopback_page(response.read().decode("utf-8")).encode("utf-8")

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            if urlsplit(self.path).path in ("/", "/index.html"):
                self.send_response(200)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(page)))
                self._common_headers()
                self.end_headers()
                self.wfile.write(page)
                return
            self._pass_through()

        def _common_headers(self) -> None:
            self.send_header("Content-Security-Policy", CSP)
            self.send_header("Cache-Control", "no-store")

        def _pass_through(self) -> None:
            try:
                upstream_response = urllib.request.urlopen(upstream + self.path, timeout=30)
            except urllib.error.HTTPError as exc:
                upstream_response = exc
            except OSError:
                self.send_error(502, "the Rerun server is not answering")
                return
            with upstream_response as response:
                self.send_response(response.status)
                for name in PASSED_HEADERS:
                    if response.headers.get(name):
                        self.send_header(name, response.headers[name])
                self._common_headers()
                if not response.headers.get("content-length"):
                    self.send_header("Connection", "close")
                    self.close_connection = True
                self.end_headers()
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                    while block := response.read(_CHUNK):
                        self.wfile.write(block)

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's name)
            pass

    server = ThreadingHTTPServer((LOOPBACK, port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="review page server", daemon=True).start()
    return server

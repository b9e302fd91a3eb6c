"""Viewer processes: the native viewer (`--open`) and the web viewer served on loopback (`--serve`).

`serve` opens exactly one port: a page server of ours on 127.0.0.1 that answers only a
request carrying the per-serve secret (a random token, the first segment of every path:
`/TOKEN/...`, compared in constant time; else 403) and a `Host` of 127.0.0.1 or localhost
with its own port (else 421: a DNS-rebinding page is refused). Under the token it serves
Rerun's web viewer app and the one `.rrd` (`/TOKEN/review.rrd`). Rerun 0.41's own servers
check neither a token nor `Host` (its gRPC port hands the whole recording to any local user),
so none of them stays open: the viewer app's files are taken once, at start, from a
short-lived `rerun --serve-web` given an HTTP URL (with a URL it starts no gRPC server; its
one port serves only the app, never data, and it is stopped before the URL is printed), and
kept in memory.

The page (`webpage`) is Rerun's, changed to keep everything the browser does on loopback.

The `rerun` process gets `CI=1`, which turns the native CLI's usage data off. Stop the
server with `ServedViewer.stop()` (or use it as a context manager); `serve_until_stopped`
serves until Ctrl-C, SIGTERM or SIGHUP.
"""

from __future__ import annotations

import contextlib
import os
import queue
import secrets
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from http.server import ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from pipeline.io.hints import has_display
from pipeline.io.processes import HELD_SIGNALS, SignalFlag, die_with_parent_preexec, handlers_set
from pipeline.model.errors import InputError
from pipeline.review.webpage import LOOPBACK, AppFile, start_page_server

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
# The viewer app's files in Rerun 0.41's web server (`re_web_viewer_server`); the first three
# are needed, the icons and the service worker only if it has them.
APP_FILES = ("index.html", "re_viewer.js", "re_viewer_bg.wasm", "favicon.ico", "apple-touch-icon.png",
             "sw.js")
NEEDED_APP_FILES = APP_FILES[:3]
RRD_MAGIC = b"RRF2"
STOP_POLL_S = 0.2   # how soon a served viewer sees its stop signal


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


def open_viewer(path: Path, serve_command: str | None = None) -> str:
    """Spawn the native viewer on `path` if there is one and a display; else say how to open it."""
    binary = rerun_binary()
    if binary and has_display():
        process = subprocess.Popen([binary, "--bind", LOOPBACK, str(path)], stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   start_new_session=True, env=rerun_env())
        return f"opened {path} in the Rerun viewer (pid {process.pid})"
    from pipeline.io import hints  # commands that run as printed (the rerun beside this interpreter)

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
    """A web viewer serving one file on loopback; stop() it (or use it as a context manager).

    `url` carries the secret: whoever has it can see the recording."""

    url: str
    page: ThreadingHTTPServer | None = None
    path: Path | None = None

    @property
    def port(self) -> int:
        return urlsplit(self.url).port or 0

    def stop(self) -> None:
        """Close the page server's port (a download under way ends with the process)."""
        if self.page is not None:
            self.page.shutdown()
            self.page.server_close()
            self.page = None

    def __enter__(self) -> ServedViewer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def serve(path: Path, *, port: int = 0, timeout: float = 30.0,
          env: dict[str, str] | None = None) -> ServedViewer:
    """Serve `path` to a browser on 127.0.0.1 only, under a fresh secret; returns once the
    URL is known. Port 0 picks a free port. The caller owns the server: `stop()` it when
    done. It never writes: `path` is only read."""
    path = Path(path)
    check_recording(path)
    app = viewer_app(timeout=timeout, env=env)
    secret = secrets.token_urlsafe(32)
    page = start_page_server(app, path, secret=secret, port=port)
    origin = f"http://{LOOPBACK}:{page.server_address[1]}"
    url = f"{origin}/{secret}/?hide_welcome_screen&persist=0&notebook=0"
    return ServedViewer(url, page, path)


def check_recording(path: Path) -> None:
    """A regular file that starts like an .rrd (never opened if it is a FIFO or a device)."""
    try:
        info = path.stat()
    except FileNotFoundError:
        raise InputError(path, None, "recording not found") from None
    except OSError as exc:
        raise InputError(path, None, f"cannot read it ({exc.strerror})") from None
    if not stat.S_ISREG(info.st_mode):
        raise InputError(path, None, "not a regular file (a folder, FIFO or device is not served)")
    try:  # O_NONBLOCK: should a FIFO have been put there since, opening it does not wait
        with os.fdopen(os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)), "rb") as handle:
            head = handle.read(len(RRD_MAGIC))
    except OSError as exc:
        raise InputError(path, None, f"cannot read it ({exc.strerror})") from None
    if head != RRD_MAGIC:
        raise InputError(path, None, "not a Rerun recording (it does not start with RRF2)")


def serve_until_stopped(path: Path, *, on_ready: Callable[[ServedViewer], None]) -> str:
    """Serve `path` (as `serve`) until Ctrl-C, SIGTERM or SIGHUP; then stop it. `on_ready`
    gets the served viewer once its URL is known (to print it).

    The signal handlers are in place before anything starts, so a signal sent as soon as the
    URL is out still stops it cleanly. The handler only records the signal, and this loop
    polls for it: a handler that set a `threading.Event` could run while the main thread held
    that Event's lock inside `wait()`, and waited on it for ever (a Ctrl-C as the URL came out,
    once in CI). Returns what happened. Call from the main thread (signal handlers live
    there)."""
    flag = SignalFlag()
    with handlers_set(HELD_SIGNALS, flag), serve(path) as served:
        if not flag.received:
            on_ready(served)
        while not flag.received:
            time.sleep(STOP_POLL_S)
    return f"stopped ({signal.Signals(flag.received[0]).name})"


def serve_review(path: Path, sources: Iterable[Path], *, refresh: str, on_note: Callable[[str], None],
                 on_ready: Callable[[ServedViewer], None]) -> str:
    """Serve an existing review on 127.0.0.1 until Ctrl-C or SIGTERM; never write it. InputError
    if it is missing (`refresh` is the command that writes it); `on_note` hears it is older
    than one of its `sources`. Returns what `serve_until_stopped` does."""
    if not os.path.lexists(path):
        raise InputError(path, None, f"missing: run `{refresh}` first (--serve only serves)")
    check_recording(path)
    stale = stale_inputs(path, sources)
    if stale:
        more = f" (and {len(stale) - 1} more)" if len(stale) > 1 else ""
        on_note(f"{path} is older than {stale[0]}{more}: it does not show "
                f"their latest contents; refresh it with `{refresh}`")
    return serve_until_stopped(path, on_ready=on_ready)


# --------------------------------------------------------------------------- the viewer app


def viewer_app(*, timeout: float = 30.0, env: dict[str, str] | None = None) -> dict[str, AppFile]:
    """The web viewer app's files, from a `rerun --serve-web` that lives only while they are
    read. It is given an HTTP URL, so it starts no gRPC server: its one port (127.0.0.1)
    serves the app, never data."""
    binary = rerun_binary()
    if binary is None:
        raise InputError(None, None, "no `rerun` binary found (install rerun-sdk)")
    # Nothing fetches this URL (the browser would, from the page Rerun prints, which we do not use).
    command = [binary, "--serve-web", "--bind", LOOPBACK, "--web-viewer-port", "0",
               f"http://{LOOPBACK}:9/unused.rrd"]
    # A new session, so the whole group can be ended; and on Linux it is told to stop if
    # this process dies before it is stopped.
    process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=rerun_env(env),
                               start_new_session=True, preexec_fn=die_with_parent_preexec())
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=_drain, args=(process.stderr, lines), daemon=True).start()
    try:
        origin = _app_origin(_wait_for_url(process, lines, timeout))
        return _read_app(origin)
    finally:
        _stop_group(process)


def _read_app(origin: str) -> dict[str, AppFile]:
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback: never a proxy
    app: dict[str, AppFile] = {}
    for name in APP_FILES:
        try:
            with opener.open(f"{origin}/{name}", timeout=60) as response:
                app[name] = AppFile(response.headers.get("content-type", "application/octet-stream"),
                                    response.read())
        except urllib.error.HTTPError:
            if name in NEEDED_APP_FILES:
                raise InputError(None, None, f"the Rerun web viewer has no {name}") from None
        except OSError as exc:
            raise InputError(None, None, f"the Rerun web viewer did not serve {name} ({exc})") from None
    return app


def _stop_group(process: subprocess.Popen[str], timeout: float = 5.0) -> None:
    """End the process group `viewer_app` created (its pid is the group id) and reap it."""
    _signal_group(process, signal.SIGTERM)
    if not _wait_group(process, timeout):
        _signal_group(process, getattr(signal, "SIGKILL", signal.SIGTERM))
        _wait_group(process, timeout)


def _signal_group(process: subprocess.Popen[str], sig: int) -> None:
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


def _app_origin(url: str) -> str:
    """The origin of the page Rerun prints (`http://127.0.0.1:W?url=...`)."""
    parts = urlsplit(url)
    if parts.scheme != "http" or parts.hostname not in LOOPBACK_HOSTS or parts.port is None:
        raise InputError(None, None, f"unexpected URL from the Rerun server: {url}")
    return f"http://{LOOPBACK}:{parts.port}"

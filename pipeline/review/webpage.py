"""The page the review server hands a browser, and the server itself (127.0.0.1 only, one
recording, under the per-serve secret; `viewer.serve` starts it).

The page is Rerun's with four changes; the last three keep everything the browser does on
loopback:

- once the viewer has started, a script fetches the recording (relative to the page, so under
  the token) and gives it to the viewer as a JS channel (`open_channel`,
  `send_rrd_to_channel`): the viewer then follows it to its end, as it did over gRPC (an
  `?url=` of an .rrd over HTTP would play it from the start instead);
- the Google Fonts links are removed (the viewer draws its own fonts);
- a script wraps `window.fetch` before the viewer loads: a request to any host other than
  127.0.0.1 / localhost is answered locally with 403 and never sent. Rerun 0.41's web viewer
  has no switch for its usage data (`CI` only reaches the native processes): it posts events
  to https://tel.rerun.io/api/pog (PostHog) and asks https://api.github.com for the latest
  release; both stop here;
- a Content-Security-Policy header limits everything else the page may load to its own origin.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import os
import re
import stat
import sys
import threading
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import unquote

LOOPBACK = "127.0.0.1"
SERVED_HOSTS = ("127.0.0.1", "localhost")  # what a browser on this machine sends as Host (we bind IPv4)
_CHUNK = 1 << 20

# Runs before the viewer: requests to anything but loopback are answered here, never sent.
FETCH_GUARD = """<script>
/* pipeline review: this page talks to 127.0.0.1 / localhost only (see pipeline/review/webpage.py) */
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
# Everything the viewer needs comes from this one origin; no other port, not even on loopback.
# Rerun's page sets window._handle once the viewer runs: then the recording is fetched (relative
# to the page: under the secret) and sent as a JS channel, which the viewer follows to its end.
RECORDING_LOADER = """<script>
/* pipeline review: load the recording into the viewer once it has started */
(() => {
  const name = NAME;
  let started;
  Object.defineProperty(window, "_handle", {
    configurable: true,
    get: () => started,
    set: (handle) => {
      started = handle;
      fetch(new URL(encodeURIComponent(name), window.location.href))
        .then((response) => {
          if (!response.ok) throw new Error(response.status + " " + response.statusText);
          return response.arrayBuffer();
        })
        .then((data) => {
          handle.open_channel("pipeline-review", name);
          handle.send_rrd_to_channel("pipeline-review", new Uint8Array(data));
        })
        .catch((error) => console.error("pipeline review: could not load " + name + ": " + error));
    },
  });
})();
</script>
"""
CSP = "default-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob: data:"


@dataclass(frozen=True)
class AppFile:
    content_type: str
    body: bytes



def loopback_page(html: str, recording: str | None = None) -> str:
    """Rerun's page without external links, with the fetch guard before anything else runs
    (and, given the recording's file name, the script that loads it)."""
    html = re.sub(r"<link\b[^>]*\bhref=\"https?://(?!127\.0\.0\.1|localhost)[^\"]*\"[^>]*>", "", html,
                  flags=re.S)
    head = re.search(r"<head[^>]*>", html)
    at = head.end() if head else 0
    loader = "" if recording is None else recording_loader(recording)
    return html[:at] + "\n" + FETCH_GUARD + loader + html[at:]


def recording_loader(name: str) -> str:
    """The script that hands the recording to the viewer once Rerun's page has started it
    (the page sets `window._handle` then)."""
    literal = json.dumps(name).replace("<", "\\u003c")  # no `</script>` inside the script
    return RECORDING_LOADER.replace("NAME", literal)


class PageServer(ThreadingHTTPServer):
    daemon_threads = True
    request_queue_size = 32  # a browser opens several connections at once

    def handle_error(self, request: Any, client_address: Any) -> None:
        """One line, never a traceback: a request we did not foresee is the client's problem."""
        kind, error = sys.exc_info()[:2]
        name = kind.__name__ if kind else "error"
        sys.stderr.write(f"review page server: a request from {client_address[0]} failed ({name}: {error})\n")


def start_page_server(app: dict[str, AppFile], path: Path, *, secret: str,
                      port: int = 0) -> ThreadingHTTPServer:
    """Serve `app` and the recording at `path` on 127.0.0.1, to requests for `/SECRET/...`
    with a Host of this server (127.0.0.1 or localhost and its port) only."""
    key = secret.encode("ascii")
    page = AppFile("text/html; charset=utf-8",
                   loopback_page(app["index.html"].body.decode("utf-8"), path.name).encode("utf-8"))
    files = {**app, "index.html": page}
    hosts: set[str] = set()

    class Handler(BaseHTTPRequestHandler):
        timeout = 60  # an idle or stalled connection does not hold a thread forever

        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            self._answer(body=True)

        def do_HEAD(self) -> None:  # noqa: N802
            self._answer(body=False)

        def _answer(self, *, body: bool) -> None:
            if self.headers.defects:  # e.g. a line that is no header: what else it meant is unknown
                self.send_error(HTTPStatus.BAD_REQUEST, "malformed headers")
                return
            named = self.headers.get_all("Host") or []
            if len(named) != 1 or named[0].strip().lower() not in hosts:
                self.send_error(HTTPStatus.MISDIRECTED_REQUEST, "not this server's Host")
                return
            target = self.path.split("?", 1)[0].split("#", 1)[0]
            if not target.startswith("/"):  # `*`, an absolute URL: not a file of ours
                self.send_error(HTTPStatus.BAD_REQUEST, "expected a path")
                return
            first, slash, rest = target[1:].partition("/")
            if not hmac.compare_digest(first.encode("utf-8", "surrogateescape"), key):
                self.send_error(HTTPStatus.FORBIDDEN)
                return
            if not slash:  # `/SECRET`: the page's relative links need the slash
                self.send_response(HTTPStatus.MOVED_PERMANENTLY)
                self.send_header("Location", f"/{secret}/" + self.path[len(target):])
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            if unquote(rest) == path.name:
                self._send_recording(body=body)
                return
            file = files.get(rest or "index.html")
            if file is None:
                self.send_error(HTTPStatus.NOT_FOUND)
                return
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", file.content_type)
            self.send_header("Content-Length", str(len(file.body)))
            self.send_header("rerun-final-length", str(len(file.body)))  # the page's load progress
            self._common_headers()
            self.end_headers()
            if body:
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                    self.wfile.write(file.body)

        def _send_recording(self, *, body: bool) -> None:
            # Opened anew for each request (a refreshed review is seen on reload); never a
            # FIFO or a device put there since (O_NONBLOCK: opening one does not wait).
            try:
                fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
            except OSError:
                self.send_error(HTTPStatus.NOT_FOUND, "the recording is gone")
                return
            with os.fdopen(fd, "rb") as handle:
                info = os.fstat(fd)
                if not stat.S_ISREG(info.st_mode):
                    self.send_error(HTTPStatus.NOT_FOUND, "the recording is not a regular file")
                    return
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(info.st_size))
                self._common_headers()
                self.end_headers()
                if body:
                    with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                        left = info.st_size
                        while left > 0 and (block := handle.read(min(_CHUNK, left))):
                            self.wfile.write(block)
                            left -= len(block)

        def _common_headers(self) -> None:
            self.send_header("Content-Security-Policy", CSP)
            self.send_header("Cache-Control", "no-store")
            self.send_header("Referrer-Policy", "no-referrer")  # the secret is in the URL
            self.send_header("X-Content-Type-Options", "nosniff")

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's name)
            pass

    server = PageServer((LOOPBACK, port), Handler)
    bound = server.server_address[1]
    hosts.update(f"{name}:{bound}" for name in SERVED_HOSTS)
    threading.Thread(target=server.serve_forever, name="review page server", daemon=True).start()
    return server

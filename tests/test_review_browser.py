"""The review as a person sees it: `pipeline review --serve` opened in headless Chromium.

Debian's `chromium` is installed by `.ci/install-system-deps` (run by `.ci/run` when it is
missing); without it this test skips, except under CI where it fails. The browser is driven
over the DevTools protocol (a small client on `websockets`): it opens the URL the command
prints, waits until the recording is loaded (the screen stops changing and the video panel
shows a picture: about a minute with software rendering on 2 cores), then moves time with
the viewer's keyboard shortcuts (Ctrl+Shift+Left: start of timeline; Ctrl+Shift+Right: end).
Screenshots and the request and console logs are kept in $TEST_ARTIFACTS/review-browser
(default .artifacts/review-browser).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import cv2
import numpy as np
import pytest
import websockets

from pipeline.io.processes import die_with_parent_preexec
from tests.builders import system_tool
from tests.procs import alive, descendants, needs_proc

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = Path(os.environ.get("TEST_ARTIFACTS", ROOT / ".artifacts")) / "review-browser"
WIDTH, HEIGHT = 1280, 800
LOOPBACK = {"127.0.0.1", "localhost", "[::1]", "::1"}
# The video panel's inside in the saved layout (the top left 3/5 of the screen, below the menu bar).
VIDEO = (slice(int(0.08 * HEIGHT), int(0.55 * HEIGHT)), slice(int(0.01 * WIDTH), int(0.55 * WIDTH)))
CTRL, SHIFT = 2, 8  # DevTools modifier bits
LOAD_TIMEOUT = 420.0


def find_chromium(*, under_ci: bool | None = None) -> str:
    """Debian's chromium; absent -> skip, except under CI where it must be there."""
    return system_tool("chromium", "Debian's `chromium`", under_ci=under_ci)


@pytest.fixture(scope="module")
def chromium() -> str:
    return find_chromium()


@pytest.mark.parametrize("under_ci", [False, True])
def test_without_chromium_skip_or_under_ci_fail(monkeypatch: pytest.MonkeyPatch, under_ci: bool) -> None:
    monkeypatch.setattr(shutil, "which", lambda _name: None)
    outcome = pytest.fail.Exception if under_ci else pytest.skip.Exception
    with pytest.raises(outcome, match="install-system-deps"):
        find_chromium(under_ci=under_ci)


# --------------------------------------------------------------------------- a small DevTools client


@dataclass
class DevTools:
    """Chrome DevTools Protocol over one page's websocket: calls, and every event kept."""

    socket: Any
    events: list[dict] = field(default_factory=list)
    _pending: dict[int, asyncio.Future] = field(default_factory=dict)
    _next: int = 0

    async def listen(self) -> None:
        async for raw in self.socket:
            message = json.loads(raw)
            if "id" in message:
                future = self._pending.pop(message["id"], None)
                if future is not None and not future.done():
                    future.set_result(message)
            else:
                self.events.append(message)

    async def call(self, method: str, **params: Any) -> dict:
        self._next += 1
        future = asyncio.get_running_loop().create_future()
        self._pending[self._next] = future
        await self.socket.send(json.dumps({"id": self._next, "method": method, "params": params}))
        reply = await asyncio.wait_for(future, 60)
        if "error" in reply:
            raise AssertionError(f"{method}: {reply['error']}")
        return reply.get("result", {})

    async def screenshot(self) -> np.ndarray:
        data = (await self.call("Page.captureScreenshot", format="png"))["data"]
        return cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)

    async def evaluate(self, expression: str) -> Any:
        result = await self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    async def press(self, key: str, code: str, key_code: int, modifiers: int = 0) -> None:
        for kind in ("rawKeyDown", "keyUp"):
            await self.call("Input.dispatchKeyEvent", type=kind, key=key, code=code, modifiers=modifiers,
                            windowsVirtualKeyCode=key_code, nativeVirtualKeyCode=key_code)


def textured(image: np.ndarray) -> bool:
    """Not blank: a real picture has spread and many colours."""
    small = image[::4, ::4].reshape(-1, 3)
    return float(image.std()) > 15 and len(np.unique(small, axis=0)) > 500


async def settle(tools: DevTools, deadline: float, name: str, *,
                 unlike: np.ndarray | None = None) -> np.ndarray:
    """Poll screenshots until two in a row are equal (and, given `unlike`, differ from it in
    the video panel); returns the last one."""
    previous = await tools.screenshot()
    while time.monotonic() < deadline:
        await asyncio.sleep(3)
        current = await tools.screenshot()
        moved = unlike is None or panel_change(current, unlike) > 2
        if np.array_equal(current, previous) and moved and textured(current[VIDEO]):
            return current
        previous = current
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(ARTIFACTS / f"unsettled-{name}.png"), previous)
    raise AssertionError(f"the viewer did not settle ({name}) in time; see {ARTIFACTS}/unsettled-{name}.png")


async def changed(tools: DevTools, before: np.ndarray, deadline: float) -> None:
    """Wait until the screen differs from `before` (the viewer drew a new frame)."""
    while time.monotonic() < deadline:
        if not np.array_equal(await tools.screenshot(), before):
            return
        await asyncio.sleep(1)
    raise AssertionError("the viewer drew nothing new")


def panel_change(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of the video panel of two screenshots (0..255)."""
    return float(np.abs(a[VIDEO].astype(np.int16) - b[VIDEO].astype(np.int16)).mean())


async def look(url: str, devtools_port: int) -> dict[str, Any]:
    """Open the review, wait for it to load, screenshot at the end and at the start of
    video_time (and at the end again)."""
    listing = urllib.request.urlopen(f"http://127.0.0.1:{devtools_port}/json/list", timeout=10)
    targets = json.loads(listing.read())
    page = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
    async with websockets.connect(page, max_size=None) as socket:
        tools = DevTools(socket)
        listener = asyncio.create_task(tools.listen())
        try:
            return await _look(tools, url)
        finally:
            listener.cancel()
            with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
                await listener


async def _look(tools: DevTools, url: str) -> dict[str, Any]:
    for domain in ("Page", "Network", "Runtime", "Log"):
        await tools.call(f"{domain}.enable")
    await tools.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT,
                     deviceScaleFactor=1, mobile=False)
    await tools.call("Emulation.setFocusEmulationEnabled", enabled=True)  # keys reach a headless page
    started = time.monotonic()
    deadline = started + LOAD_TIMEOUT
    await tools.call("Page.navigate", url=url)
    while not await tools.evaluate("typeof window._handle === 'object'"):  # the viewer app is up
        assert time.monotonic() < deadline, "the viewer did not start"
        await asyncio.sleep(2)
    # Loaded: the viewer follows the data as it streams in, so the screen stands still once
    # all of it is there (the time cursor at the end of video_time).
    shots = {"end": await settle(tools, deadline, "loaded")}
    loaded_s = time.monotonic() - started
    await tools.evaluate("document.getElementById('the_canvas_id').focus()")
    # Pause first (else it plays on from the start), and let a frame pass (the play button
    # changes): two keys handled in one frame would run in the viewer's order, not ours.
    await tools.press(" ", "Space", 32)
    await changed(tools, shots["end"], time.monotonic() + 60)
    await tools.press("ArrowLeft", "ArrowLeft", 37, CTRL | SHIFT)  # start of the timeline
    shots["start"] = await settle(tools, time.monotonic() + 120, "start", unlike=shots["end"])
    phases = {"loaded": loaded_s, "moved": time.monotonic() - started - loaded_s}
    return {"shots": shots, "events": tools.events, "phases": phases}




# --------------------------------------------------------------------------- the test


def drain(stream: Any, lines: queue.Queue[str]) -> None:
    for line in stream:
        lines.put(line)


def first_match(lines: queue.Queue[str], pattern: str, timeout: float, seen: list[str]) -> re.Match[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        seen.append(line)
        if match := re.search(pattern, line):
            return match
    raise AssertionError(f"no line like {pattern!r} within {timeout:.0f} s: {''.join(seen[-10:])}")


def console_errors(events: list[dict]) -> list[str]:
    out = []
    for event in events:
        params = event.get("params", {})
        if event["method"] == "Runtime.consoleAPICalled" and params["type"] in ("error", "assert"):
            out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
        elif event["method"] == "Log.entryAdded" and params["entry"]["level"] == "error":
            out.append(f"{params['entry']['text']} ({params['entry'].get('url', '')})")
        elif event["method"] == "Runtime.exceptionThrown":
            out.append(params["exceptionDetails"].get("text", "exception"))
    return out


def requested(events: list[dict]) -> list[str]:
    """Every URL the page asked for (requests, redirects, websockets), from the Network domain."""
    urls = [e["params"]["request"]["url"] for e in events if e["method"] == "Network.requestWillBeSent"]
    return urls + [e["params"]["url"] for e in events if e["method"] == "Network.webSocketCreated"]


def leaves_loopback(url: str) -> bool:
    parts = urlsplit(url)
    return parts.scheme not in ("data", "blob") and (parts.hostname or "") not in LOOPBACK


@needs_proc
def test_review_in_a_real_browser(chromium: str, corrected_run: dict, tmp_path: Path) -> None:
    session, out = corrected_run["session"], corrected_run["out"]
    env = {**os.environ, "CI": "1", "PYTHONPATH": str(ROOT)}
    serve_lines: queue.Queue[str] = queue.Queue()
    browser_lines: queue.Queue[str] = queue.Queue()
    command = [sys.executable, "-m", "pipeline.cli", "review", str(session), "--out", str(out), "--serve"]
    server = subprocess.Popen(command, cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, start_new_session=True,
                              preexec_fn=die_with_parent_preexec())
    browser = None
    seen: list[str] = []
    try:
        threading.Thread(target=drain, args=(server.stdout, serve_lines), daemon=True).start()
        url = first_match(serve_lines, r"127\.0\.0\.1 only: (\S+)", 60, seen).group(1)
        browser = subprocess.Popen(
            [chromium, "--headless", "--no-sandbox", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
             "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
             f"--window-size={WIDTH},{HEIGHT}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            start_new_session=True, preexec_fn=die_with_parent_preexec())
        threading.Thread(target=drain, args=(browser.stderr, browser_lines), daemon=True).start()
        listening = first_match(browser_lines, r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", 60, [])
        port = int(listening.group(1))
        seen_by = asyncio.run(look(url, port))
    finally:
        if browser is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(browser.pid, signal.SIGKILL)
            browser.wait(timeout=20)
        started = descendants(server.pid)
        server.send_signal(signal.SIGTERM)
        code = server.wait(timeout=30)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGKILL)

    shots, events = seen_by["shots"], seen_by["events"]
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for name, image in shots.items():
        cv2.imwrite(str(ARTIFACTS / f"review-{name.replace(' ', '-')}.png"), image)
    urls = requested(events)
    messages = [str(e["params"]["args"][0].get("value", "")) for e in events
                if e["method"] == "Runtime.consoleAPICalled" and e["params"]["args"]]
    guarded = [m for m in messages if "not sent (loopback only)" in m]
    (ARTIFACTS / "review-browser.json").write_text(json.dumps({
        "url": url, "seconds": {k: round(v, 1) for k, v in seen_by["phases"].items()}, "requests": urls,
        "console_errors": console_errors(events), "kept_on_loopback_by_the_page": guarded}, indent=2))

    # What a person sees: a picture, and the video panel changes with video_time.
    assert all(textured(image) for image in shots.values())
    assert panel_change(shots["start"], shots["end"]) > 5
    # Nothing went wrong in the viewer, and nothing left the machine.
    assert console_errors(events) == []
    assert any(u.endswith("re_viewer_bg.wasm") for u in urls) and len(urls) > 3
    assert [u for u in urls if leaves_loopback(u)] == []
    # Stopping the server stops every process it started.
    assert code == 0
    assert not [pid for pid in started if alive(pid)]

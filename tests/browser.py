"""A small Chrome DevTools Protocol client for tests: headless Chromium, one page at a time.

`Chromium` starts the browser (`--headless=new --remote-debugging-port=0`) in its own
process group with a private profile folder, reads the port it chose from the profile's
DevToolsActivePort file, and speaks CDP over one WebSocket (the `websockets` package,
sync client). `Chromium.open(url)` makes a page target, attaches to it (flat sessions),
turns on the Page, Runtime, Log and Network domains, navigates and waits for the load
event; the returned `Page` evaluates JavaScript, takes screenshots, and keeps what the
page reported on the way: console errors, uncaught exceptions, Log-domain errors and
failed requests (`Page.problems`).

Protocol reference: https://chromedevtools.github.io/devtools-protocol/
"""

from __future__ import annotations

import base64
import collections
import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from websockets.sync.client import ClientConnection, connect

__all__ = ["CHROMIUM_NAMES", "CdpError", "Chromium", "Page", "find_chromium"]

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
START_TIMEOUT_S = 30.0  # wall time for the browser to write DevToolsActivePort
CALL_TIMEOUT_S = 30.0  # wall time for one CDP command's answer
BACKLOG_EVENTS = 10_000  # the newest events kept for `Chromium.wait_event`


class CdpError(RuntimeError):
    """The browser did not start, answered a command with an error, or went silent."""


def find_chromium() -> str | None:
    """The Chromium binary: $TANDEM_CHROMIUM if set, else the first of CHROMIUM_NAMES on PATH."""
    env = os.environ.get("TANDEM_CHROMIUM")
    if env:
        return shutil.which(env)
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


@dataclass
class Page:
    """One attached page target: `evaluate`, `screenshot`, and the problems it reported."""

    browser: Chromium
    session_id: str
    target_id: str
    problems: list[str] = field(default_factory=list)

    def call(self, method: str, **params) -> dict:
        """One CDP command in this page's session; its result."""
        return self.browser.call(method, session_id=self.session_id, **params)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression (awaited if a promise, returned by value)."""
        r = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            text = d.get("exception", {}).get("description") or d.get("text")
            raise CdpError(f"JavaScript error: {text}")
        return r["result"].get("value")

    def screenshot(self, path: Path) -> Path:
        """The whole page (beyond the viewport) as a PNG at path."""
        m = self.call("Page.getLayoutMetrics")
        size = m.get("cssContentSize") or m["contentSize"]
        clip = {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}
        r = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True, clip=clip)
        path = Path(path)
        path.write_bytes(base64.b64decode(r["data"]))
        return path

    def _event(self, method: str, params: dict) -> None:
        """Keep what counts as a problem: console errors, exceptions, failed requests."""
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            args = [str(a.get("value", a.get("description", ""))) for a in params.get("args", [])]
            self.problems.append(f"console.{params['type']}: {' '.join(args)}")
        elif method == "Runtime.exceptionThrown":
            d = params.get("exceptionDetails", {})
            text = d.get("exception", {}).get("description") or d.get("text")
            self.problems.append(f"uncaught exception: {text}")
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            e = params["entry"]
            self.problems.append(
                f"log error ({e.get('source')}): {e.get('text')} {e.get('url', '')}"
            )
        elif method == "Network.loadingFailed":
            self.problems.append(
                f"request failed: {params.get('errorText')} ({params.get('type')}, "
                f"request {params.get('requestId')})"
            )
        elif method == "Network.responseReceived":
            resp = params.get("response", {})
            if int(resp.get("status") or 0) >= 400:
                self.problems.append(f"HTTP {resp['status']}: {resp.get('url', '')[:200]}")


class Chromium:
    """Headless Chromium with a DevTools WebSocket; use as a context manager.

    binary: the executable (`find_chromium()`); the profile lives in a temporary folder
    removed at exit. As root, Chromium's sandbox cannot start: `--no-sandbox` then.
    """

    def __init__(self, binary: str, window: tuple[int, int] = (1200, 900)):
        self.binary = binary
        self.window = window
        self._ids = itertools.count(1)
        self._pages: dict[str, Page] = {}
        # events seen, for wait_event (a load event can come before navigate's answer)
        self._backlog: collections.deque[tuple[str | None, str, dict]] = collections.deque(
            maxlen=BACKLOG_EVENTS
        )
        self._ws: ClientConnection | None = None
        self._proc: subprocess.Popen | None = None
        self._profile: tempfile.TemporaryDirectory | None = None

    def __enter__(self) -> Chromium:
        self._profile = tempfile.TemporaryDirectory(prefix="tandem-chromium-")
        try:
            self._start(Path(self._profile.name))
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start(self, profile: Path) -> None:
        cmd = [
            self.binary,
            "--headless=new",
            "--remote-debugging-port=0",
            f"--user-data-dir={profile}",
            f"--window-size={self.window[0]},{self.window[1]}",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-gpu",
            "--disable-dev-shm-usage",  # containers: a small /dev/shm
            "--disable-extensions",
            "--disable-background-networking",
            "--disable-sync",
            "--mute-audio",
            "about:blank",
        ]
        if os.geteuid() == 0:
            cmd.insert(1, "--no-sandbox")
        self.stderr_path = profile / "chromium.stderr"
        with open(self.stderr_path, "w") as err:
            self._proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                start_new_session=True,
            )  # fmt: skip
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + START_TIMEOUT_S
        lines: list[str] = []
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise CdpError(
                    f"{self.binary} exited with status {self._proc.returncode} before "
                    f"DevTools was up: {self._stderr_tail()}"
                )
            with contextlib.suppress(FileNotFoundError):
                lines = port_file.read_text().split()
            if len(lines) >= 2:
                break
            time.sleep(0.05)
        else:
            raise CdpError(f"{self.binary} wrote no DevToolsActivePort within {START_TIMEOUT_S} s")
        port, path = int(lines[0]), lines[1]
        # a context manager (websockets 17.1 warns on a bare connect()); closed by close()
        self._ws = connect(
            f"ws://127.0.0.1:{port}{path}", max_size=None, open_timeout=10
        ).__enter__()

    def _stderr_tail(self, n: int = 5) -> str:
        with contextlib.suppress(OSError):
            return " | ".join(self.stderr_path.read_text().strip().splitlines()[-n:])
        return ""

    def call(self, method: str, session_id: str | None = None, **params) -> dict:
        """Send one command; dispatch events until its answer; its result (CdpError if error)."""
        if self._ws is None:
            raise CdpError("the browser is not running")
        msg_id = next(self._ids)
        msg: dict = {"id": msg_id, "method": method, "params": params}
        if session_id is not None:
            msg["sessionId"] = session_id
        self._ws.send(json.dumps(msg))
        deadline = time.monotonic() + CALL_TIMEOUT_S
        while True:
            reply = self._receive(deadline, method)
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise CdpError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    def wait_event(self, session_id: str, method: str, timeout_s: float = CALL_TIMEOUT_S) -> dict:
        """The params of the page's event `method`: one that came while a command waited for
        its answer (taken from the backlog), else the next to arrive."""
        for i, (sid, name, params) in enumerate(self._backlog):
            if sid == session_id and name == method:
                del self._backlog[i]
                return params
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._receive(deadline, method)
            if msg.get("method") == method and msg.get("sessionId") == session_id:
                self._backlog.pop()  # _receive kept it: taken now
                return msg.get("params", {})

    def _receive(self, deadline: float, waiting_for: str) -> dict:
        """The next message (events go to their page's problem list on the way)."""
        left = deadline - time.monotonic()
        if left <= 0:
            raise CdpError(f"no answer to {waiting_for} in time")
        try:
            raw = self._ws.recv(timeout=left)
        except TimeoutError:
            raise CdpError(f"no answer to {waiting_for} in time") from None
        msg = json.loads(raw)
        if "method" in msg:
            params = msg.get("params", {})
            page = self._pages.get(msg.get("sessionId", ""))
            if page is not None:
                page._event(msg["method"], params)
            self._backlog.append((msg.get("sessionId"), msg["method"], params))
        return msg

    def open(self, url: str, timeout_s: float = CALL_TIMEOUT_S) -> Page:
        """A new page at url, loaded (the load event fired), its domains enabled first."""
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        page = Page(self, session, target)
        self._pages[session] = page
        for domain in ("Page", "Runtime", "Log", "Network"):
            page.call(f"{domain}.enable")
        nav = page.call("Page.navigate", url=url)
        if nav.get("errorText"):
            raise CdpError(f"navigation to {url} failed: {nav['errorText']}")
        # the load event of this document (about:blank's may come late: not that one)
        deadline = time.monotonic() + timeout_s
        while True:
            self.wait_event(session, "Page.loadEventFired", deadline - time.monotonic())
            if page.evaluate("document.readyState === 'complete' && location.href") == url:
                return page

    def close(self) -> None:
        """Browser.close, then end the process group (SIGKILL after 5 s), remove the profile."""
        if self._ws is not None:
            with contextlib.suppress(Exception):
                self._ws.send(json.dumps({"id": next(self._ids), "method": "Browser.close"}))
            with contextlib.suppress(Exception):
                self._ws.__exit__(None, None, None)  # closes the connection
            self._ws = None
        if self._proc is not None:
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait()
            # helpers (zygote, GPU, renderer) share the group: end any left behind
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self._proc.pid, signal.SIGKILL)
            self._proc = None
        if self._profile is not None:
            with contextlib.suppress(OSError):
                self._profile.cleanup()
            self._profile = None

"""Headless Chromium for the browser test: find (or install) it, take screenshots, speak CDP.

The DevTools protocol runs over ``--remote-debugging-pipe``: Chromium reads JSON commands from
its fd 3 and writes responses and events to its fd 4, each message ending in a NUL byte. That
needs no extra package (no websocket client) and opens no port.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
INSTALL_SCRIPT = ROOT / "scripts" / "install-chromium.sh"

# the flags of the brief: no sandbox (root in a container), no GPU, nothing phoning home
BASE_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-default-apps", "--disable-extensions", "--hide-scrollbars",
              "--force-device-scale-factor=1", "--mute-audio")


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


def ensure_chromium() -> tuple[str | None, str]:
    """The chromium binary, installing it with scripts/install-chromium.sh when missing.

    Returns ``(path or None, what happened)``.
    """
    path = find_chromium()
    if path:
        return path, "found"
    try:
        r = subprocess.run(["sh", str(INSTALL_SCRIPT)], capture_output=True, text=True,
                           timeout=900)
        log = (r.stdout + r.stderr).strip()
    except (OSError, subprocess.TimeoutExpired) as e:
        log = f"{type(e).__name__}: {e}"
    return find_chromium(), f"install script: {log[-2000:]}"


def screenshot(chromium: str, url: str, png: Path, *, width: int, height: int,
               user_data_dir: Path, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """``chromium --headless --screenshot=png url`` with logging on stderr (``--v=0``)."""
    cmd = [chromium, *BASE_FLAGS, f"--user-data-dir={user_data_dir}", "--enable-logging=stderr",
           "--v=0", f"--window-size={width},{height}", f"--screenshot={png}", url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)


def _high_fd(fd: int) -> int:
    """A duplicate of ``fd`` numbered 10 or more (so that fds 3 and 4 can be set in the child)."""
    new = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return new


class CDPError(RuntimeError):
    pass


class Browser:
    """Chromium with the DevTools protocol on a pipe; one page session (flattened)."""

    def __init__(self, chromium: str, *, user_data_dir: Path, width: int = 1280,
                 height: int = 1000) -> None:
        to_r, to_w = (_high_fd(f) for f in os.pipe())  # we write commands, chromium reads fd 3
        from_r, from_w = (_high_fd(f) for f in os.pipe())  # chromium writes fd 4, we read

        def child_fds() -> None:  # runs in the child between fork and exec
            os.dup2(to_r, 3)  # dup2 makes 3 and 4 inheritable; the originals are close-on-exec
            os.dup2(from_w, 4)

        cmd = [chromium, *BASE_FLAGS, f"--user-data-dir={user_data_dir}",
               "--remote-debugging-pipe", f"--window-size={width},{height}", "about:blank"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, close_fds=False,
                                     preexec_fn=child_fds)
        os.close(to_r)
        os.close(from_w)
        self._w, self._r = to_w, from_r
        self._buf = b""
        self._next_id = 0
        self.events: list[dict[str, Any]] = []
        self.session: str | None = None

    # ---- transport ---------------------------------------------------------------------------

    def _send(self, method: str, params: dict | None = None, *, session: str | None = None) -> int:
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        data = json.dumps(msg).encode("utf-8") + b"\0"
        while data:
            n = os.write(self._w, data)
            data = data[n:]
        return self._next_id

    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CDPError("timed out waiting for chromium")
            ready, _, _ = select.select([self._r], [], [], left)
            if ready:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise CDPError(f"chromium closed the pipe (exit {self.proc.poll()})")
                self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def call(self, method: str, params: dict | None = None, *, page: bool = True,
             timeout_s: float = 60.0) -> dict[str, Any]:
        """Send a command (to the page session unless ``page=False``); its result."""
        mid = self._send(method, params, session=self.session if page else None)
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._read_message(deadline)
            if msg.get("id") == mid:
                if "error" in msg:
                    raise CDPError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)

    def wait_event(self, method: str, timeout_s: float = 60.0) -> dict[str, Any]:
        for ev in self.events:
            if ev["method"] == method:
                return ev
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._read_message(deadline)
            if "method" in msg:
                self.events.append(msg)
                if msg["method"] == method:
                    return msg

    def drain(self, quiet_s: float = 0.5) -> None:
        """Collect events until none arrives for ``quiet_s``."""
        while True:
            try:
                msg = self._read_message(time.monotonic() + quiet_s)
            except CDPError:
                return
            if "method" in msg:
                self.events.append(msg)

    # ---- page --------------------------------------------------------------------------------

    def open_page(self) -> None:
        """Attach to the start page and switch on what the test watches."""
        targets = self.call("Target.getTargets", page=False)["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self.session = self.call("Target.attachToTarget",
                                 {"targetId": page["targetId"], "flatten": True},
                                 page=False)["sessionId"]
        for domain in ("Page", "Network", "Runtime", "Log"):
            self.call(f"{domain}.enable")

    def navigate(self, url: str, timeout_s: float = 60.0) -> None:
        self.events.clear()
        res = self.call("Page.navigate", {"url": url})
        if res.get("errorText"):
            raise CDPError(f"navigate {url}: {res['errorText']}")
        self.wait_event("Page.loadEventFired", timeout_s)
        self.drain()

    def evaluate(self, expression: str) -> Any:
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                             "awaitPromise": True})
        if "exceptionDetails" in res:
            raise CDPError(f"evaluate: {res['exceptionDetails']}")
        return res["result"].get("value")

    def close(self) -> str:
        """Close the browser; returns its stderr."""
        with contextlib.suppress(CDPError, OSError):
            self.call("Browser.close", page=False, timeout_s=10)
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        for fd in (self._w, self._r):
            with contextlib.suppress(OSError):
                os.close(fd)
        return err.decode("utf-8", "replace") if isinstance(err, bytes) else (err or "")

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.close()

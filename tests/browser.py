"""Headless Chromium for tests, driven over the DevTools protocol (tornado's websocket client).

Debian's `chromium` package (installed by .ci/run); a test without it skips, except on CI
(``CI`` set), where it fails.
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from tornado.websocket import websocket_connect

_LISTENING = re.compile(r"DevTools listening on (ws://\S+)")


def chromium_or_skip() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs Debian's package)")
        pytest.skip("chromium is not installed")
    return exe


class Browser:
    """One headless Chromium and one page; `evaluate` runs JS in it and returns the value."""

    def __init__(self, width: int = 1400, height: int = 900) -> None:
        exe = chromium_or_skip()
        self._profile = tempfile.mkdtemp(prefix="fsitl-chromium-")
        # its log to a file: a pipe nobody reads would fill and stall it
        self._log = open(Path(self._profile) / "stderr.log", "w+")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
             "--remote-debugging-port=0", f"--user-data-dir={self._profile}",
             f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=self._log, text=True)
        self._loop = asyncio.new_event_loop()
        self._ids = itertools.count(1)
        try:
            browser_ws = self._devtools_url()
            port = int(browser_ws.split(":")[2].split("/")[0])
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                pages = [t for t in json.load(r) if t["type"] == "page"]
            url = pages[0]["webSocketDebuggerUrl"]

            async def connect() -> Any:  # the future must belong to this loop
                return await websocket_connect(url, max_message_size=2**28)

            self._ws = self._loop.run_until_complete(connect())
        except BaseException:
            self.close()
            raise

    def _devtools_url(self, timeout_s: float = 60.0) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = _LISTENING.search(Path(self._log.name).read_text(errors="replace"))
            if m:
                return m.group(1)
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise RuntimeError("chromium did not start its DevTools endpoint: "
                           + Path(self._log.name).read_text(errors="replace")[-500:])

    def _call(self, method: str, **params: Any) -> dict[str, Any]:
        msg_id = next(self._ids)

        async def go() -> dict[str, Any]:
            await self._ws.write_message(json.dumps({"id": msg_id, "method": method,
                                                     "params": params}))
            while True:
                raw = await asyncio.wait_for(self._ws.read_message(), 60.0)
                if raw is None:
                    raise RuntimeError("chromium closed the DevTools socket")
                reply = json.loads(raw)
                if reply.get("id") == msg_id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply["result"]

        return self._loop.run_until_complete(go())

    def open(self, url: str) -> None:
        self._call("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        res = self._call("Runtime.evaluate", expression=expression, returnByValue=True,
                         awaitPromise=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"page error: {res['exceptionDetails']}")
        return res["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 60.0) -> Any:
        """Poll `expression` until it is truthy; its value."""
        end = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > end:
                raise TimeoutError(f"page: {expression} stayed falsy for {timeout_s:g} s")
            time.sleep(0.2)

    def screenshot(self, path: Path) -> Path:
        data = self._call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None:
            ws.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        self._loop.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""A headless Chromium driven over the Chrome DevTools protocol, for the tests of the browser views.

Chromium comes from the distribution's packages (``apt-get install chromium``; ``.ci/run`` installs it);
:func:`find_chromium` is None without it and the tests skip saying so.  The protocol's websocket is
spoken with tornado's client (tornado comes with Dask's distributed and with Bokeh: no extra package).
Everything stays on 127.0.0.1: ``--remote-debugging-address`` is loopback and the browser is told to
make no other connections (no first-run, no sync, no component updates).
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request

__all__ = ["Chromium", "SHOW_TAB", "TABLE2_PROBE", "find_chromium"]

#: JavaScript: the rows of the report's ``#table2`` (Bokeh renders a Div inside a shadow root, so the search
#: goes through them): [{c: controller, s: scenario, cells: {key: [data-value or null, text shown]}}], or null.
TABLE2_PROBE = (
    "(() => { const find = (root) => { const t = root.querySelector('#table2'); if (t) return t;"
    " for (const el of root.querySelectorAll('*')) { if (el.shadowRoot) { const f = find(el.shadowRoot);"
    " if (f) return f; } } return null; }; const t = find(document); if (!t) return null;"
    " const rows = Array.from(t.querySelectorAll('tr[data-controller]')).map(tr => ({c: tr.dataset.controller,"
    " s: tr.dataset.scenario, cells: Object.fromEntries(Array.from(tr.querySelectorAll('td')).map(td =>"
    " [td.dataset.key, [td.dataset.value === undefined ? null : Number(td.dataset.value), td.textContent]]))}));"
    " return rows.length ? rows : null })()")
SHOW_TAB = ("(() => {{ const t = Bokeh.documents[0].roots()[0]; t.active = t.tabs.findIndex(p => p.title === '{}');"
            " return t.active }})()")

_CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    for name in _CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Chromium:
    """One headless browser with one page; ``evaluate``, ``navigate``, ``screenshot``, console errors."""

    def __init__(self, width: int = 1280, height: int = 900, timeout_s: float = 20.0):
        exe = find_chromium()
        if exe is None:
            raise RuntimeError("no chromium on PATH")
        self._profile = tempfile.mkdtemp(prefix="softseg-chromium-")
        args = [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--no-first-run", "--no-default-browser-check", "--disable-sync", "--disable-extensions",
                "--disable-component-update", "--disable-background-networking", "--metrics-recording-only",
                "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
                f"--user-data-dir={self._profile}", f"--window-size={width},{height}", "about:blank"]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        port = None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                if self.proc.poll() is not None:
                    break
                continue
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            if m:
                port = int(m.group(1))
                break
        if port is None:
            self.close()
            raise RuntimeError("chromium did not open its DevTools port")
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        page = next(t for t in targets if t.get("type") == "page")
        self._loop = asyncio.new_event_loop()
        self._ids = itertools.count(1)
        self._events: list[dict] = []
        self._ws = self._loop.run_until_complete(self._connect(page["webSocketDebuggerUrl"]))
        self.call("Runtime.enable")
        self.call("Log.enable")
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                  mobile=False)

    async def _connect(self, url):
        from tornado.websocket import websocket_connect

        return await websocket_connect(url, max_message_size=256 * 1024 * 1024)

    async def _call(self, method: str, params: dict, timeout_s: float):
        i = next(self._ids)
        await self._ws.write_message(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = await asyncio.wait_for(self._ws.read_message(), timeout_s)
            if msg is None:
                raise RuntimeError("the DevTools connection closed")
            d = json.loads(msg)
            if d.get("id") == i:
                if "error" in d:
                    raise RuntimeError(f"{method}: {d['error']}")
                return d.get("result", {})
            if "method" in d:
                self._events.append(d)

    def call(self, method: str, timeout_s: float = 20.0, **params) -> dict:
        return self._loop.run_until_complete(self._call(method, params, timeout_s))

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page (None when it throws)."""
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in r:
            return None
        return r.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 15.0, poll_s: float = 0.2):
        """Poll ``expression`` until it is truthy; its value, or None at the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            v = self.evaluate(expression)
            if v:
                return v
            time.sleep(poll_s)
        return None

    def console_errors(self) -> list[str]:
        """Console errors and uncaught exceptions seen so far (drains pending events first)."""
        self.evaluate("0")
        out = []
        for e in self._events:
            m, p = e["method"], e.get("params", {})
            if m == "Runtime.exceptionThrown":
                out.append(p.get("exceptionDetails", {}).get("text", "exception"))
            elif m == "Runtime.consoleAPICalled" and p.get("type") == "error":
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(p["entry"].get("text", "log error"))
        return out

    def screenshot(self, path) -> None:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        with open(path, "wb") as fh:
            fh.write(base64.b64decode(data))

    def close(self) -> None:
        try:
            if getattr(self, "_ws", None) is not None:
                self._ws.close()
            if getattr(self, "_loop", None) is not None:
                self._loop.close()
        finally:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
            shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

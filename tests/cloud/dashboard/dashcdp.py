"""A tiny Chrome DevTools Protocol client over ``--remote-debugging-pipe`` (no websockets, no
driver download): Debian's chromium reads commands on fd 3 and writes answers on fd 4, each a
JSON message ended by a NUL byte. Enough to open a page, evaluate JavaScript, click, take
screenshots and collect the page's errors (exceptions, console errors, failed loads).
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import subprocess
import threading
import time
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--disable-default-apps", "--mute-audio",
         "--hide-scrollbars", "--remote-debugging-pipe"]


class CDPError(RuntimeError):
    pass


def _high(fd: int) -> int:
    new = fcntl.fcntl(fd, fcntl.F_DUPFD, 20)
    os.close(fd)
    return new


class Browser:
    def __init__(self, profile: Path, log: Path, flags: tuple[str, ...] = ()):
        # fds for the child: it reads our commands on 3 and writes replies on 4 (set up by the
        # shell's redirections, so no preexec_fn runs in this threaded process)
        cmd_r, self._cmd_w = os.pipe()
        self._out_r, out_w = os.pipe()
        cmd_r, out_w = _high(cmd_r), _high(out_w)   # never 3 or 4 themselves
        args = " ".join(FLAGS + list(flags) + [f"--user-data-dir={profile}"])
        sh = f"exec {CHROMIUM} {args} about:blank 3<&{cmd_r} 4>&{out_w} {cmd_r}<&- {out_w}>&-"
        self.proc = subprocess.Popen(["/bin/bash", "-c", sh], pass_fds=(cmd_r, out_w),
                                     stdout=open(log, "ab"), stderr=subprocess.STDOUT)
        os.close(cmd_r)
        os.close(out_w)
        self._id = 0
        self._lock = threading.Lock()
        self._replies: dict[int, dict] = {}
        self._cv = threading.Condition()
        self.events: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        buf = b""
        with os.fdopen(self._out_r, "rb", buffering=0) as f:
            while True:
                chunk = f.read(1 << 16)
                if not chunk:
                    break
                buf += chunk
                while b"\0" in buf:
                    raw, buf = buf.split(b"\0", 1)
                    msg = json.loads(raw)
                    with self._cv:
                        if "id" in msg:
                            self._replies[msg["id"]] = msg
                        else:
                            self.events.append(msg)
                        self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 30.0) -> dict:
        with self._lock:
            self._id += 1
            mid = self._id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout_s
        with self._cv:
            while mid not in self._replies:
                left = end - time.monotonic()
                if left <= 0 or not self._reader.is_alive():
                    raise CDPError(f"{method}: no answer from chromium")
                self._cv.wait(left)
            reply = self._replies.pop(mid)
        if "error" in reply:
            raise CDPError(f"{method}: {reply['error']}")
        return reply.get("result", {})

    def page(self, width: int = 1400, height: int = 1000) -> "Page":
        tid = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        sid = self.send("Target.attachToTarget", {"targetId": tid, "flatten": True})["sessionId"]
        p = Page(self, sid, tid)
        p.send("Page.enable")
        p.send("Runtime.enable")
        p.send("Log.enable")
        p.send("Emulation.setDeviceMetricsOverride",
               {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        return p

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout_s=5)
        except CDPError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        try:
            os.close(self._cmd_w)
        except OSError:
            pass


class Page:
    def __init__(self, browser: Browser, session: str, target: str):
        self.b, self.session, self.target = browser, session, target

    def close(self) -> None:
        self.b.send("Target.closeTarget", {"targetId": self.target})

    def send(self, method: str, params: dict | None = None, timeout_s: float = 30.0) -> dict:
        return self.b.send(method, params, self.session, timeout_s)

    def errors(self) -> list[str]:
        """What went wrong in the page so far, one line each: uncaught exceptions, console.error
        and failed assertions, and the browser's error log entries (a failed load, a CSP refusal;
        not the 404 of /favicon.ico, which the browser asks for by itself)."""
        out = []
        for e in list(self.b.events):
            if e.get("sessionId") != self.session:
                continue
            p = e.get("params", {})
            if e["method"] == "Runtime.exceptionThrown":
                d = p["exceptionDetails"]
                out.append(f"exception at {d.get('url', '?')}:{d.get('lineNumber', 0) + 1}: "
                           f"{(d.get('exception') or {}).get('description') or d.get('text')}")
            elif e["method"] == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(f"console.{p['type']}: " + " ".join(
                    str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
            elif e["method"] == "Log.entryAdded" and p["entry"].get("level") == "error" \
                    and not p["entry"].get("url", "").endswith("/favicon.ico"):
                out.append(f"log: {p['entry'].get('text')} ({p['entry'].get('url', '')})")
        return out

    def size(self, width: int, height: int) -> None:
        """The viewport's size in CSS pixels (one page per test: a background page draws no frames)."""
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    def goto(self, url: str) -> None:
        """Load ``url`` afresh (the same URL with a #fragment would only scroll, not reload)."""
        if self.js("location.href") == url:
            self.send("Page.reload", {"ignoreCache": True})
            time.sleep(0.2)
        else:
            self.send("Page.navigate", {"url": url})
        self.wait("document.readyState === 'complete'", 20, "the page to load")

    def js(self, expr: str, timeout_s: float = 30.0):
        r = self.send("Runtime.evaluate", {"expression": expr, "returnByValue": True,
                                           "awaitPromise": True}, timeout_s)
        if "exceptionDetails" in r:
            details = r["exceptionDetails"]
            raise CDPError(f"{expr[:80]}: {details.get('exception', {}).get('description') or details}")
        return r.get("result", {}).get("value")

    def wait(self, expr: str, timeout_s: float, what: str, every_s: float = 0.1):
        end = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < end:
            try:
                last = self.js(expr)
            except CDPError as exc:
                last = exc
            if last and not isinstance(last, Exception):
                return last
            time.sleep(every_s)
        errors = self.errors()   # a page error is most often why
        raise CDPError(f"timed out after {timeout_s:g} s waiting for {what} ({expr[:100]}): {last!r}"
                       + (f"; the page's errors: {errors}" if errors else ""))

    def screenshot(self, path: Path, full: bool = True) -> Path:
        params = {"format": "png"}
        if full:
            h = self.js("Math.ceil(document.documentElement.scrollHeight)") or 1000
            w = self.js("Math.ceil(document.documentElement.scrollWidth)") or 1400
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": w, "height": min(h, 12000), "scale": 1})
        data = self.send("Page.captureScreenshot", params, timeout_s=60)["data"]
        path.write_bytes(base64.b64decode(data))
        return path

"""Helpers every process-level test uses: a free port, a bounded wait, a console script run."""

from __future__ import annotations

import asyncio
import logging
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (callers retry if it is taken)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s: float, what: str, every_s: float = 0.2, tolerate=()):
    """Poll ``pred`` until it returns something truthy; fail the test after ``timeout_s``.

    Exceptions of the types in ``tolerate`` count as "not yet" (e.g. a server still starting).
    """
    end = time.monotonic() + timeout_s
    last = None
    while True:
        try:
            last = pred()
        except tolerate as exc:
            last = exc
        if last and not isinstance(last, Exception):
            return last
        if time.monotonic() > end:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what} (last: {last!r})")
        time.sleep(every_s)


def cli(*args, timeout=120, check=True) -> subprocess.CompletedProcess:
    """Run a console script of this environment (``cli("machdr-agent", "log")``)."""
    r = subprocess.run([str(BIN / args[0]), *args[1:]], capture_output=True, text=True,
                       timeout=timeout)
    if check and r.returncode != 0:
        pytest.fail(f"{' '.join(args)} exited {r.returncode}: {r.stderr.strip()[-800:]}")
    return r


def spawn(root: Path, name: str, *args: str) -> subprocess.Popen:
    """Start a console script in ``root`` with its output appended to ``root/<name>.log``."""
    log = open(root / f"{name}.log", "ab")
    return subprocess.Popen([str(BIN / args[0]), *args[1:]], stdout=log,
                            stderr=subprocess.STDOUT, cwd=root)


def toml_text(doc: dict) -> str:
    """A TOML document from nested dicts of str/int/float/bool/list values (tables last)."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    def table(prefix: str, d: dict) -> list[str]:
        lines = [f"[{prefix}]"] if prefix else []
        lines += [f"{k} = {value(v)}" for k, v in d.items() if not isinstance(v, dict)]
        for k, v in d.items():
            if isinstance(v, dict):
                lines += table(f"{prefix}.{k}" if prefix else k, v)
        return lines
    return "\n".join(table("", doc)) + "\n"


def agent_doc(endpoint: str, *, duration_s: float = 3.0, **daemon) -> dict:
    """An agent.toml for the simulated mcu5x on a test router: short sweeps, fast periods."""
    return {"agent": {"machine": "mcu5x", "out_dir": "captures", "spool_dir": "spool"},
            "zenoh": {"connect": [endpoint], "connect_timeout_ms": 3000},
            "upload": {"ack_timeout_s": 3.0},
            "daemon": {"state_dir": "state", "policy": "auto", "monitor_rate_hz": 200.0,
                       "status_period_s": 0.5, "resend_period_s": 1.0, **daemon},
            "excitation": {"velocity": {"duration_s": duration_s},
                           "position": {"duration_s": duration_s}}}


def cloud_doc(endpoint: str, *, summary_s: float = 1.0, **cloud) -> dict:
    """A cloud.toml that joins a test router as a client (the router is the test's)."""
    return {"cloud": {"data_dir": "cloud-data", **cloud},
            "zenoh": {"listen": [], "connect": [endpoint]},
            "monitor": {"summary_s": summary_s}}


# --- a daemon's components in this process --------------------------------------------------------

class LoopThread:
    """An asyncio loop on its own thread, standing in for the daemon's loop (no signal handlers)."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="test-loop", daemon=True)
        self.thread.start()

    def run(self, coro, timeout: float = 60.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


async def _cancel(tasks) -> None:
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


@contextmanager
def running(daemon):
    """Start a Daemon's components on a LoopThread, as Daemon.run does; close them in reverse."""
    lt = LoopThread()
    daemon.loop = lt.loop
    started = []
    try:
        for c in daemon.components:
            lt.run(c.start(daemon))
            started.append(c)
        yield lt
    finally:
        lt.run(_cancel(list(daemon._tasks)))
        for c in reversed(started):
            try:
                lt.run(c.close())
            except Exception:  # pragma: no cover - reported by the test that caused it
                logging.getLogger("testkit").exception("closing %s", c.name)
        daemon.pool.shutdown(wait=True, cancel_futures=True)
        lt.stop()


def audit_entries(state: Path, machine_id: str = "mcu5x") -> list:
    """Every entry of an agent's audit log (``<state>/audit.db``), opened and closed again."""
    from machdr.agent.audit import AuditLog
    log = AuditLog(Path(state) / "audit.db", machine_id)
    try:
        return log.entries()
    finally:
        log.close()


def run_main(main, capsys, *argv) -> tuple[int, str, str]:
    """A CLI's ``main`` run in this process: (exit code, stdout, stderr)."""
    try:
        main(list(argv))
        rc = 0
    except SystemExit as e:
        rc = int(e.code or 0)
    out = capsys.readouterr()
    return rc, out.out, out.err


def kpp_recommendation(rec_id: str, seq: int, factor: float, machine_id: str = "mcu5x"):
    """A recommendation for the built-in mcu5x moving Kpp of X and Z by ``factor`` (Y peaks
    +1.1 dB at its file gains: the agent would refuse a recommendation that includes it)."""
    import datetime as dt

    from machdr.shared import machine
    from machdr.shared.axismodel import AxisModel
    from machdr.shared.recommendation import AxisRecommendation, LoopPrediction, Recommendation
    m = machine.load("mcu5x")
    axes = []
    for a in ("X", "Z"):
        g = m.axes[a].gains
        axes.append(AxisRecommendation(
            axis=a, before=g, after=g.update(kpp=g.kpp * factor),
            model=AxisModel.from_axis(a, m.axes[a]),
            predicted={"velocity": LoopPrediction(), "position": LoopPrediction()}))
    return Recommendation(rec_id=rec_id, machine_id=machine_id, seq=seq,
                          created_utc=dt.datetime.now(dt.timezone.utc).isoformat(), axes=axes)

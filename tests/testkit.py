"""Helpers every process-level test uses: a free port, a bounded wait, a console script run."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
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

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

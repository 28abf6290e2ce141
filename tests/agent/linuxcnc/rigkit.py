"""A running HAL rig for the LinuxCNC tests, and the skip when LinuxCNC is not installed.

Only one HAL session can run on a computer, so each test module starts its own rig (module
scope) and stops it when it ends; the tests of a module share it.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from machdr.agent.hal import INSTALL_HINT

HAVE_LINUXCNC = shutil.which("halrun") is not None and shutil.which("halcompile") is not None
needs_linuxcnc = pytest.mark.skipif(not HAVE_LINUXCNC,
                                    reason=f"LinuxCNC is not installed: {INSTALL_HINT}")

# A machine file nobody tuned for the rig: a two-axis lathe, 5 mm leads, 4 kHz servo rate, Z's
# travel away from zero (the rig starts it mid-travel, through the gate's base).
LATHE = """
[machine]
id = "lathe2"
name = "Two-axis test lathe"
controller = "LinuxCNC"
sample_rate_hz = 4000

[axes.X]
kind = "linear"
lead_mm = 5.0
kt = 0.9
current_loop_hz = 1500.0
delay_s = 0.0004
current_limit_a = 60.0
travel_mm = [-20.0, 150.0]
max_following_error_mm = 2.0
[axes.X.plant]
jm = 0.0021
bm = 0.05
mt = 42.0
ct = 2600.0
k = 4.1e7
[axes.X.gains]
kpp = 30.0
kvp = 0.6
kvi = 60.0

[axes.Z]
kind = "linear"
lead_mm = 5.0
kt = 1.2
current_loop_hz = 1500.0
delay_s = 0.0004
current_limit_a = 80.0
travel_mm = [-400.0, -10.0]
max_following_error_mm = 2.0
[axes.Z.plant]
jm = 0.0035
bm = 0.09
mt = 95.0
ct = 4100.0
k = 6.3e7
[axes.Z.gains]
kpp = 25.0
kvp = 0.9
kvi = 80.0
"""


def cli(module: str, *args, timeout: float = 300) -> subprocess.CompletedProcess:
    code = f"from machdr.{module}.cli import main; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=timeout)


def halcmd(*args) -> str:
    p = subprocess.run(["halcmd", *args], capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip()


def getp(name: str) -> float:
    v = halcmd("getp", name)
    return {"TRUE": 1.0, "FALSE": 0.0}.get(v, None) if v in ("TRUE", "FALSE") else float(v)


@contextlib.contextmanager
def rig(machine: str, folder: Path, *extra: str):
    """``machdr-sim hal-rig --start`` for ``machine`` in ``folder``; its JSON line; --stop at the end."""
    r = cli("simulator", "hal-rig", "--machine", machine, "--dir", str(folder), "--start", *extra,
            timeout=600)
    assert r.returncode == 0, r.stderr
    try:
        yield json.loads(r.stdout.strip().splitlines()[-1])
    finally:
        s = cli("simulator", "hal-rig", "--dir", str(folder), "--stop")
        assert s.returncode == 0, s.stderr

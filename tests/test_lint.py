"""The code passes ruff as configured in pyproject.toml ([tool.ruff]: E, F, W, B at 120 columns),
run with the venv's ruff (pinned in requirements.lock) on every folder of Python code."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUFF = Path(sys.executable).parent / "ruff"
FOLDERS = ("agent", "cloud", "shared", "simulator", "bench", "tests")


def _ruff(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    if not RUFF.is_file():
        pytest.fail(f"{RUFF} is missing: ruff is pinned in requirements.lock (rm -r .venv; make .venv)")
    return subprocess.run([str(RUFF), "check", "--no-cache", "--output-format", "concise", *args],
                          cwd=cwd, capture_output=True, text=True, timeout=120)


def test_ruff_finds_nothing():
    r = _ruff(*FOLDERS)
    assert r.returncode == 0, f"ruff check {' '.join(FOLDERS)}:\n{r.stdout}{r.stderr}"


def test_ruff_uses_the_project_settings(tmp_path):
    """The check can fail: the project's settings catch an unused import, a 121-column line and
    a mutable default (E, F, B), and allow 120 columns."""
    bad = tmp_path / "bad.py"
    bad.write_text("import os\n\n\ndef f(x=[]):\n    return x\n\n\n"
                   f"S = {'x' * 115!r}\nT = {'x' * 114!r}\n")
    r = _ruff("--config", str(ROOT / "pyproject.toml"), bad.name, cwd=tmp_path)
    found = set(re.findall(r"^bad\.py:(\d+):\d+: (\w+)", r.stdout, re.M))
    assert r.returncode == 1 and found == {("1", "F401"), ("4", "B006"), ("8", "E501")}, r.stdout + r.stderr

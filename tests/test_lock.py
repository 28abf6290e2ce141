"""requirements.lock pins everything pyproject.toml asks for (build, run, test), and `make .venv`
installed exactly the lock."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from tests import lockfile

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"


def _requirements() -> list[str]:
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return (doc["build-system"]["requires"] + doc["project"]["dependencies"]
            + doc["project"]["optional-dependencies"]["test"])


@pytest.mark.parametrize("req", _requirements())
def test_the_lock_pins_every_requirement_within_its_range(req):
    r = Requirement(req)
    pinned = lockfile.pins(LOCK)
    assert lockfile.canonical(r.name) in pinned, f"{r.name} is not in requirements.lock: make lock"
    version = pinned[lockfile.canonical(r.name)]
    assert r.specifier.contains(version, prereleases=True), \
        f"requirements.lock has {r.name}=={version}, outside {r.specifier}: make lock"


def test_every_pin_carries_its_hashes():
    """So pip checks every download against the lock (it does so for all or for none)."""
    entries = [e for e in LOCK.read_text().replace("\\\n", " ").splitlines()
               if "==" in e.split("#")[0]]
    assert entries and all("--hash=sha256:" in e for e in entries), \
        [e for e in entries if "--hash=sha256:" not in e]


@pytest.mark.skipif(Path(sys.prefix).resolve() != (ROOT / ".venv").resolve(),
                    reason="not the project's .venv (make test-latest, or a venv of your own)")
def test_the_project_venv_holds_exactly_the_lock():
    assert lockfile.drift(LOCK) == [], "the .venv differs from requirements.lock: rm -r .venv; make .venv"

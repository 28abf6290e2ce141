"""requirements.lock read as {name: version}, and how an environment differs from it.

``python tests/lockfile.py requirements.lock`` prints the differences (``make test-latest`` uses it
to show what drifted); the tests in test_lock.py use the same functions.
"""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

from packaging.markers import Marker

PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)\s*(?:;\s*(.*?))?\s*\\?$")


def canonical(name: str) -> str:
    """The normalised distribution name (PEP 503): ``Pydantic_Core`` -> ``pydantic-core``."""
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(lock: Path) -> dict[str, str]:
    """Every ``name==version`` of the lock whose environment marker holds here."""
    out = {}
    for line in Path(lock).read_text().splitlines():
        m = PIN.match(line)
        if m:
            name, version, marker = m.groups()
            if not marker or Marker(marker).evaluate():
                out[canonical(name)] = version
    return out


def installed() -> dict[str, str]:
    """Every distribution of the running interpreter's environment, by canonical name."""
    return {canonical(d.metadata["Name"]): d.version for d in metadata.distributions()}


def drift(lock: Path, own: str = "machdr") -> list[str]:
    """One line per package installed at another version than the lock's, missing, or extra."""
    want, have = pins(lock), installed()
    out = [f"{n}: lock {want[n]}, installed {have.get(n, 'nothing')}"
           for n in sorted(want) if have.get(n) != want[n]]
    out += [f"{n}: installed {have[n]}, not in the lock" for n in sorted(set(have) - set(want))
            if n != own]
    return out


if __name__ == "__main__":
    lines = drift(Path(sys.argv[1] if len(sys.argv) > 1 else "requirements.lock"))
    print("\n".join(lines) if lines else "every package at the lock's version")

"""A fresh install puts everything under the machdr namespace, and the console scripts exist;
the build (with the environment's setuptools, pinned in requirements.lock) warns of nothing."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def test_fresh_install_has_only_the_machdr_namespace(tmp_path):
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                        "--no-build-isolation", "--target", str(target), str(ROOT)],
                       check=True, capture_output=True, text=True)
    # setuptools' deprecations (a license table, data folders that look like packages) scroll
    # pages past `make .venv`; pip's own "WARNING:" lines come from the machine's pip config
    assert not re.findall(r"\w+Warning\b.*", r.stderr), r.stderr
    top = {p.name for p in target.iterdir() if not p.name.endswith((".dist-info", ".egg-info"))}
    assert "machdr" in top
    assert not top & {"agent", "cloud", "shared", "simulator", "tests", "bench"}, top - {"machdr"}
    pkg = target / "machdr"
    for sub in ("agent", "cloud", "shared", "simulator"):
        assert (pkg / sub / "__init__.py").is_file()
    assert (pkg / "shared" / "machines" / "mcu5x.toml").is_file()
    entry = next(target.glob("machdr-*.dist-info")) / "entry_points.txt"
    text = entry.read_text()
    for script in ("machdr-agent", "machdr-cloud", "machdr-sim"):
        assert script in text
    # The installed copy imports on its own, away from the checkout.
    out = subprocess.run([sys.executable, "-c", "import machdr.shared.machine as m; print(m.load('mcu5x').id)"],
                         cwd=tmp_path, env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "mcu5x"

"""One running system for the folder (session scope): router, cloud with dashboard, manual-policy
agent, every axis captured. A test that needs a recommendation pending asks for ``pending``, which
makes a new one if an earlier test approved it, so the tests pass in any order. Screenshots go to
one folder, named at the end of the run."""

from __future__ import annotations

from pathlib import Path

import pytest

SHOTS: dict[str, Path] = {}


@pytest.fixture(scope="session")
def dash(tmp_path_factory):
    from tests.cloud.dashboard import dashsys
    from machdr.shared import zconf
    root = tmp_path_factory.mktemp("dashboard")
    endpoint = f"tcp/127.0.0.1:{dashsys.free_port()}"
    with zconf.router([endpoint]):
        s = None
        try:
            s = dashsys.bring_up(root, endpoint)
            yield s
        finally:
            if s is not None:
                codes = {}
                for name in list(s.procs):
                    try:
                        codes[name] = s.stop(name)
                    except Exception:
                        s.procs.get(name) and s.procs[name].kill()
                        codes[name] = "killed"
                assert all(c == 0 for c in codes.values()), (codes, s.log("cloud")[-3000:])


@pytest.fixture
def pending(dash) -> str:
    """The id of the recommendation pending on the agent (and shown on the dashboard)."""
    return dash.ensure_pending()


@pytest.fixture(scope="session")
def shots(tmp_path_factory) -> Path:
    """The screenshots' folder: $MACHDR_SCREENSHOTS if set (kept), else a pytest temporary one."""
    import os
    keep = os.environ.get("MACHDR_SCREENSHOTS")
    d = Path(keep) if keep else tmp_path_factory.mktemp("dashboard-screenshots")
    d.mkdir(parents=True, exist_ok=True)
    SHOTS["dir"] = d
    return d


def pytest_terminal_summary(terminalreporter):
    if "dir" in SHOTS:
        files = sorted(p.name for p in SHOTS["dir"].glob("*.png"))
        terminalreporter.write_line(f"dashboard screenshots in {SHOTS['dir']}: {', '.join(files)}")

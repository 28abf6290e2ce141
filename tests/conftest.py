"""Shared fixtures: an in-process Zenoh router on a free 127.0.0.1 port (multicast scouting off),
client sessions that are always closed, and per-test folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.testkit import free_port


def pytest_terminal_summary(terminalreporter, config):
    """The order's seed at the end too, beside any failure (``-q`` hides pytest-randomly's header):
    every test sets up what it needs, so any order must pass."""
    seed = getattr(config.option, "randomly_seed", None)
    if config.pluginmanager.hasplugin("randomly") and isinstance(seed, int):
        terminalreporter.write_line(f"random test order; repeat it with "
                                    f"-p randomly --randomly-seed={seed}")


@pytest.fixture
def zenoh_router():
    """Endpoint (``tcp/127.0.0.1:PORT``) of a router running in this process for one test."""
    from machdr.shared import zconf
    for _ in range(5):  # the port may be taken between probing and listening
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cm = zconf.router([endpoint])
        try:
            cm.__enter__()
        except zconf.ZenohError:
            continue
        break
    else:
        pytest.fail("could not start an in-process Zenoh router")
    try:
        yield endpoint
    finally:
        cm.__exit__(None, None, None)


@pytest.fixture
def zenoh_client(zenoh_router):
    """Factory of client sessions to the test router; all closed at teardown."""
    from machdr.shared import zconf
    opened = []

    def make():
        cm = zconf.session("client", connect=[zenoh_router], connect_timeout_ms=5000)
        s = cm.__enter__()
        opened.append(cm)
        return s

    yield make
    for cm in reversed(opened):
        cm.__exit__(None, None, None)


@pytest.fixture
def dirs(tmp_path: Path) -> dict[str, Path]:
    """Per-test folders: out (capture files), spool (agent), data (cloud)."""
    d = {k: tmp_path / k for k in ("out", "spool", "data")}
    for p in d.values():
        p.mkdir()
    return d

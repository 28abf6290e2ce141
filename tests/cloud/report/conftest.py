"""One real tuned history of mcu5x and its report, shared by the folder's tests (session scope:
built once, about 5 s, and only read afterwards)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cloud.report import rephistory


@pytest.fixture(scope="session")
def tuned(tmp_path_factory) -> dict:
    """{store, data_dir, machine, rec}: every axis captured, identified, tuned, applied, and X
    and C re-captured at the new gains."""
    h = rephistory.build(tmp_path_factory.mktemp("history"))
    yield h
    h["store"].close()


@pytest.fixture(scope="session")
def report(tuned, tmp_path_factory) -> Path:
    """The report of the tuned history (out/report.html and its PNG files)."""
    from machdr.cloud.report import write_report
    return write_report(tuned["store"], tuned["data_dir"], "mcu5x",
                        tmp_path_factory.mktemp("report"))

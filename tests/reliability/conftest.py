"""Fixtures of the fuzz tests (test_fuzz_cloud.py, test_fuzz_agent.py)."""

from __future__ import annotations

import logging

import pytest

from tests.reliability.fuzzkit import Refusals


@pytest.fixture
def refusals():
    """Machine Dr.'s log records go to a counter only (pytest's capture would keep 10k records)."""
    lg = logging.getLogger("machdr")
    h = Refusals()
    old = (lg.level, lg.propagate)
    lg.addHandler(h)
    lg.setLevel(logging.INFO)
    lg.propagate = False
    try:
        yield h
    finally:
        lg.removeHandler(h)
        lg.setLevel(old[0])
        lg.propagate = old[1]

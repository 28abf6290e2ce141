"""A retune after one axis is re-captured starts every member from the gains it has now.

A real history (rephistory: captured, identified, tuned, applied); then X is captured again at
its applied gains and the group is retuned. The axes that were not re-captured still have models
captured at the machine file's gains: their "before" must be the applied gains (followed through
the agent's reported changes), or the agent would refuse the recommendation as stale — and, with
the stale set, the cloud would have tuned from the wrong starting point.
"""

from __future__ import annotations

import math

import pytest

from machdr.agent.policy import Policy, check
from machdr.cloud.config import default
from machdr.cloud.pipeline import Pipeline
from machdr.shared.gains import Gains
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.cloud.report import rephistory

pytestmark = pytest.mark.slow


def test_the_retune_before_gains_are_the_applied_ones(tmp_path):
    h = rephistory.build(tmp_path, verify_axes=())
    m, store, first = h["machine"], h["store"], h["rec"]
    applied = {a.axis: a.after for a in first.axes}
    with SimulatedTNC640(m, realism=True, seed=9) as sim:
        for a, g in applied.items():
            sim.write_gains(a, Gains(**g.model_dump()))
        rephistory._store_capture(store, h["data_dir"], rephistory._capture(
            sim, m, "X", ["velocity", "position"], tmp_path / "spool", 2.5))
        pipe = Pipeline(default(), store, h["data_dir"])
        assert pipe.identify("mcu5x", "X")
        again = pipe.tune("mcu5x", "X")
        assert again is not None and again.rec_id != first.rec_id
        for ax in again.axes:
            want = applied[ax.axis]
            assert all(math.isclose(getattr(ax.before, k), getattr(want, k), rel_tol=1e-9)
                       for k in ("kpp", "kvp", "kvi")), (ax.axis, ax.before, want)
        current = {a: Gains(**g.model_dump()) for a, g in applied.items()}
        stale = [r for rs in check(m, again, current, Policy()).values() for r in rs
                 if "other gains" in r]
        assert not stale, stale
    store.close()

"""Captures taken while the axis runs with feedforward and a notch: the capture carries every
setting, and the identification models what was measured (the velocity loop with the filters in
it, the position loop's tracking response)."""

import math

import pytest

from machdr.cloud import engine
from machdr.shared import machine

M = machine.load("mcu5x")
NOTCH = {"type": "notch", "freq_hz": 300.0, "bandwidth_hz": 60.0, "depth_db": -12.0}


def capture(axis, out, gains, realism):
    from machdr.agent.capture import plan_capture, run
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    with SimulatedTNC640(M, realism=realism, seed=7) as sim:
        sim.write_gains(axis, gains)
        plan = plan_capture(M, axis, ["velocity", "position"], AgentConfig(), sim.read_gains(axis),
                            sim.read_state(axis).position, duration_s=3.0)
        plan.check()
        return run(sim, plan, out)


def _settings(axis, ff: bool):
    ax = M.axes[axis]
    je = ax.plant.jm + ((ax.plant.mt or 0.0) * ax.r_m_rad**2 if ax.kind == "linear" else 0.0)
    # (on A, whose current limit is 10 A, the acceleration feedforward of a chirp to 2 kHz
    # saturates the drive: the capture is then not linear, and the fit is poor)
    acc = 0.5 * je / ax.kt if ax.kind == "linear" else 0.0
    extra = dict(vel_ff=1.0, acc_ff=acc, ff_time_s=0.001) if ff else {}
    return ax.gains.update(filters=[NOTCH], **extra)


# With acceleration feedforward a position-loop chirp to 2 kHz would need a feedforward current
# growing as w^2: the capture plan scaled X's sweep from 0.48 mm to 1.8 um, where the table's
# friction dominates and the fit was refused. The position loop is therefore captured with the
# feedforward off (it does not change the feedback loops), and the capture says so per loop.


@pytest.mark.parametrize("axis,ff,realism", [("X", False, True), ("A", False, True),
                                             ("X", True, False), ("A", True, False),
                                             ("X", True, True),
                                             ("A", True, True)])
def test_identification_with_settings_running(tmp_path, axis, ff, realism):
    ax = M.axes[axis]
    g = _settings(axis, ff)
    res = capture(axis, tmp_path, g, realism)
    assert not res.aborted, res.reason
    assert res.meta.gains.same(g)                   # the capture says what the axis ran with
    pos = res.meta.excitation["position"]
    assert (pos.gains is not None) == ff           # ... and what its position loop ran with
    if ff:
        assert pos.gains.same(g.without_ff()) and pos.gains.filters == g.filters
    assert not res.gains_restored                   # put back by the capture, read back, not by the guard
    ident = engine.identify_captures(M, [res.written.capture])[0]
    assert ident.gains.same(g)
    assert ident.params["jm"] == pytest.approx(ax.plant.jm, rel=0.02)
    if ax.kind == "linear":
        assert ident.resonance_hz == pytest.approx(math.sqrt(ax.plant.k / ax.plant.mt) / (2 * math.pi),
                                                   rel=0.02)
    assert ident.fit_error < 0.02

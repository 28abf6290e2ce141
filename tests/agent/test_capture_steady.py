"""The constant-speed segments of a capture (docs/capture.md, "Constant speeds"): planned,
predicted and checked against the envelope like the chirps, run inside it, recorded in the file
(and read back, and recovered) beside the chirps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.agent.capture import AxisCapture, Start
from machdr.agent.config import AgentConfig
from machdr.agent.safety import Envelope
from machdr.shared import capturefile, machine
from machdr.shared.errors import SafetyAbort
from machdr.simulator.tnc640 import SimulatedTNC640

M = machine.load("mcu5x")
CFG = AgentConfig()


@pytest.mark.parametrize("axis", list(M.axes))
def test_segments_stay_inside_the_envelope(axis, tmp_path):
    ax = M.axes[axis]
    job = AxisCapture(M, axis, ["velocity"], CFG, duration_s=1.0)
    plan = job.plan(Start(ax.gains, 0.0))
    sr = plan.steady.run
    p = sr.prediction
    budget = (CFG.limits.steady_excursion_mm * 1e-3 if ax.kind == "linear"
              else math.radians(CFG.limits.steady_excursion_deg))
    assert max(-p.excursion_min, p.excursion_max) <= budget
    if ax.current_limit_a:
        assert p.peak_current_a <= CFG.limits.auto_current_fraction * ax.current_limit_a
    assert p.duration_s <= 1.5            # the default capture: a second or so longer
    speeds = np.abs(sr.speeds_rad_s)
    assert len(set(np.round(speeds, 9))) == 2 and sorted(np.sign(sr.speeds_rad_s)) == [-1, -1, 1, 1]
    with SimulatedTNC640(M, realism=True, seed=1) as sim:
        res = job.run(sim, tmp_path, plan=plan)
    assert not res.aborted, res.reason
    rec = capturefile.read(res.path).steady
    env = Envelope.of(axis, ax, CFG.limits, 0.0)
    assert env.travel_lo <= rec.position.min() and rec.position.max() <= env.travel_hi
    # the measured excursion (from where the chirps left the axis) is the predicted one (the
    # model has no friction: within 10 %)
    span, rel = max(-p.excursion_min, p.excursion_max), rec.position - rec.position[0]
    assert rel.min() == pytest.approx(p.excursion_min, abs=0.1 * span)
    assert rel.max() == pytest.approx(p.excursion_max, abs=0.1 * span)
    if ax.current_limit_a:
        assert np.max(np.abs(rec.current_a)) <= CFG.limits.current_fraction * ax.current_limit_a
    for (a, b), v in zip(sr.windows, sr.speeds_rad_s):   # settled: the command held, speed on it
        assert np.all(rec.command[a:b] == v)
        r = ax.r_m_rad if ax.kind == "linear" else 1.0
        slope = np.polyfit(np.arange(b - a) / sim.sample_rate_hz, rec.position[a:b], 1)[0] / r
        # the loop holds the *measured* speed's mean on the command; quantised coarser than
        # its noise, the true speed is off by up to half a step (why the cloud uses the slope)
        q = 2 * math.pi / ax.realism.encoder_counts_per_rev * sim.sample_rate_hz
        assert slope == pytest.approx(v, rel=2e-3, abs=0.5 * q)


def test_segments_leaving_the_travel_refuse_the_capture():
    """Near the travel's end the chirps fit but the segments do not: refused, nothing moves."""
    ax = M.axes["Y"]
    env = Envelope.of("Y", ax, CFG.limits, 0.0)
    start = env.travel_lo + 3e-3       # 3 mm inside: the chirps' 2 mm fit, the segments' 4.7 do not
    off = AgentConfig.model_validate({"excitation": {"steady": {"enabled": False}}})
    AxisCapture(M, "Y", ["velocity", "position"], off).plan(Start(ax.gains, start))   # passes
    with pytest.raises(SafetyAbort, match="constant-speed segments: axis Y: predicted excursion"):
        AxisCapture(M, "Y", ["velocity", "position"], CFG).plan(Start(ax.gains, start))


def test_no_segments_without_the_velocity_loop_or_when_off():
    ax = M.axes["X"]
    assert AxisCapture(M, "X", ["position"], CFG).plan(Start(ax.gains, 0.0)).steady is None
    off = AgentConfig.model_validate({"excitation": {"steady": {"enabled": False}}})
    assert AxisCapture(M, "X", ["velocity"], off).plan(Start(ax.gains, 0.0)).steady is None


def test_segments_round_trip_and_recover(tmp_path):
    with SimulatedTNC640(M, realism=True, seed=2) as sim:
        res = AxisCapture(M, "A", ["velocity"], CFG, duration_s=1.0).run(sim, tmp_path)
    w = res.written.capture
    cap = capturefile.read(res.path)
    assert cap.meta.steady == w.meta.steady and cap.end.steady.n_samples == len(cap.steady)
    assert list(cap.recordings) == ["velocity"] and cap.steady.loop == "velocity"
    for s in ("command", "position", "current_a"):
        assert np.array_equal(getattr(cap.steady, s), getattr(w.steady, s))
    # a file cut inside its constant-speed run: the strict reader refuses, recovery keeps the prefix
    data = res.path.read_bytes()
    part = tmp_path / "cut.mcap.part"
    part.write_bytes(data[: len(data) // 8])
    with pytest.raises(capturefile.CaptureFileError):
        capturefile.read(part)
    try:
        got = capturefile.read(part, recover=True)
    except capturefile.CaptureFileError as exc:     # only the steady run's blocks: nothing of a loop
        assert "nothing recoverable" in str(exc)
    else:
        assert got.steady is None or got.steady.aborted

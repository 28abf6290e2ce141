"""Captures at a chosen position (`capture --position-mm`): the axis is moved there inside the
envelope, captured, and moved back; on a screw whose stiffness varies along the travel the
identification at each position finds that position's table mode."""

from __future__ import annotations

import json
import math

import pytest

from machdr.agent.capture import AxisCapture
from machdr.agent.move import move_profile
from machdr.agent.config import AgentConfig
from machdr.agent.handlers import _position
from machdr.cloud import engine
from machdr.shared import machine
from machdr.shared.errors import ConfigError, SafetyAbort
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.simulator.simhelp import MCU5X, with_axis
from tests.testkit import cli

CFG = AgentConfig()
Y = MCU5X.axes["Y"]
LO, HI = Y.travel_mm
K_AT = [[LO, 0.7 * Y.plant.k], [0.5 * (LO + HI), Y.plant.k], [HI, 1.3 * Y.plant.k]]
VARIED = with_axis(MCU5X, "Y", plant={**Y.plant.model_dump(), "k_at": K_AT})


def test_move_profile_is_smooth_and_ends_on_the_target():
    p = move_profile(0.1, 1000 / 6e4, 10_000.0)
    assert p[0] == 0.0 and p[-1] == pytest.approx(0.1)
    v = (p[1:] - p[:-1]) * 10_000.0
    assert max(abs(v)) == pytest.approx(1000 / 6e4, rel=1e-3)       # the configured peak speed
    assert abs(v[0]) < 1e-3 and abs(v[-1]) < 1e-3                    # starts and ends at rest


def test_capture_at_a_position_and_back(tmp_path):
    m = machine.load("mcu5x")
    with SimulatedTNC640(m, realism=True, seed=2) as sim:
        origin, g = sim.read_state("Y").position, sim.read_gains("Y")
        res = AxisCapture(m, "Y", ["velocity", "position"], CFG, duration_s=1.0,
                          position=0.15).run(sim, tmp_path)
        assert not res.aborted, res.reason
        assert res.meta.start_position == pytest.approx(0.15, abs=1e-5)
        rec = res.written.capture.recordings["velocity"]
        assert abs(rec.position.mean() - 0.15) < 0.003                  # excited around 150 mm
        assert sim.read_state("Y").position == pytest.approx(origin, abs=1e-5)
        assert sim.read_gains("Y").same(g)


def test_a_position_outside_the_travel_is_refused_before_anything_moves(tmp_path):
    m = machine.load("mcu5x")
    with SimulatedTNC640(m, realism=False) as sim:
        origin = sim.read_state("Y").position
        job = AxisCapture(m, "Y", ["velocity"], CFG, duration_s=1.0, position=(HI - 1.0) * 1e-3)
        with pytest.raises(SafetyAbort, match="outside the usable travel"):
            job.run(sim, tmp_path)
        assert sim.read_state("Y").position == origin
        assert not list(tmp_path.iterdir())


def _mode_at(pos_m: float, tmp_path) -> float:
    with SimulatedTNC640(VARIED, realism=True, seed=4) as sim:
        res = AxisCapture(VARIED, "Y", ["velocity", "position"], CFG, duration_s=3.0,
                          position=pos_m).run(sim, tmp_path)
    assert not res.aborted, res.reason
    return engine.identify_captures(VARIED, [res.written.capture])[0].resonance_hz


def test_identification_at_each_position_finds_its_table_mode(tmp_path):
    p = VARIED.axes["Y"].plant
    for pos_mm in (LO + 40.0, HI - 40.0):
        want = math.sqrt(p.k_at_m(pos_mm * 1e-3) / p.mt) / (2 * math.pi)
        got = _mode_at(pos_mm * 1e-3, tmp_path)
        assert got == pytest.approx(want, rel=0.02), pos_mm
    # the two ends differ by far more than that: the position is what the capture measured
    assert math.sqrt(p.k_at_m((HI - 40) * 1e-3) / p.k_at_m((LO + 40) * 1e-3)) > 1.2


@pytest.mark.parametrize("bad", ["0.1", float("nan"), True, [0.1]])
def test_a_requests_position_must_be_a_finite_number(bad):
    with pytest.raises(ConfigError, match="finite number"):
        _position({"position": bad})
    assert _position({}) is None and _position({"position": 0.1}) == 0.1


def test_the_cli_takes_the_position_in_the_axis_unit():
    r = cli("machdr-agent", "capture", "--axis", "A", "--position-mm", "10", "--no-publish", check=False)
    assert r.returncode != 0 and "use --position-deg for A" in r.stderr
    r = cli("machdr-agent", "capture", "--axis", "Y", "--position-mm", "100", "--dry-run", "--json")
    assert json.loads(r.stdout)["start_position_mm"] == pytest.approx(100.0)   # planned there


def test_an_axis_standing_in_the_travel_margin_may_move_inward_only(tmp_path):
    # an axis at its home at the travel's end (inside the margin): the move into the usable
    # travel is allowed; a target in the margin, or a start outside the travel, is not
    from machdr.agent.move import move_axis
    m = with_axis(MCU5X, "Y", travel_mm=(-2.0, 600.0))     # 0 mm, where the control starts: its home
    with SimulatedTNC640(m, realism=True, seed=3) as sim:
        assert sim.read_state("Y").position == 0.0
        assert move_axis(sim, m, CFG, "Y", 0.3) == pytest.approx(0.3, abs=1e-4)
        with pytest.raises(SafetyAbort, match="outside the usable travel"):
            move_axis(sim, m, CFG, "Y", 0.001)                  # back into the margin
    # a capture at a position from there: done, and back at the usable travel's end (the margin
    # is no place to end a move)
    with SimulatedTNC640(m, realism=True, seed=4) as sim:
        res = AxisCapture(m, "Y", ["velocity"], CFG, duration_s=0.5, position=0.3).run(sim, tmp_path)
        assert not res.aborted and res.meta.start_position == pytest.approx(0.3, abs=1e-4)
        lo = m.axes["Y"].travel_si[0] + CFG.limits.travel_margin_mm * 1e-3
        assert sim.read_state("Y").position == pytest.approx(lo, abs=1e-4)
    # a start off the machine file's travel is not widened to: the move's pre-check refuses it
    from machdr.agent.move import _inward
    from machdr.agent.safety import Envelope, Prediction
    env = _inward(Envelope.of("Y", m.axes["Y"], CFG.limits, -0.003), -0.003)
    with pytest.raises(SafetyAbort, match="start position"):
        env.precheck(Prediction(loop="position", excursion_min=0.0, excursion_max=0.3,
                                peak_current_a=0.0, peak_following_error=0.0, duration_s=1.0))

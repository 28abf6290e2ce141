"""The simulated TNC640 runs a schedule: the settings at the measured position every control step."""

from __future__ import annotations

import numpy as np
import pytest

from machdr.shared.errors import GainError
from machdr.shared.schedule import GainSchedule
from machdr.simulator import engine
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.simulator.simhelp import MCU5X

Y = MCU5X.axes["Y"]
G = Y.gains
LO, HI = Y.travel_mm


def sched(g_lo, g_mid, g_hi):
    return GainSchedule(points=[{"position_mm": LO, "gains": g_lo}, {"position_mm": 0.0, "gains": g_mid},
                                {"position_mm": HI, "gains": g_hi}])


def run(gains, schedule, ref, start=0.0):
    plant = engine.discretise(Y, 1 / MCU5X.machine.sample_rate_hz)
    st = engine.initial_state(plant, start)
    return engine.run(plant, engine.Sensors(), gains, engine.DriveLimits(), st, "position", ref,
                      schedule=schedule)


def test_a_schedule_at_its_points_runs_the_points_settings():
    soft, stiff = G.update(kpp=0.7 * G.kpp, kvp=0.8 * G.kvp), G.update(kpp=1.3 * G.kpp, kvi=1.5 * G.kvi)
    s = sched(soft, G, stiff)
    x0 = 0.5 * LO * 1e-3          # halfway to the soft end: a quarter of the way between points
    ref = x0 + 1e-6 * np.sin(2 * np.pi * 20 * np.arange(2000) / MCU5X.machine.sample_rate_hz)
    a, b = run(s.at(x0), s, ref, x0), run(s.at(x0), None, ref, x0)
    # 1 µm around x0: the gains move by 1e-6 of their span, the response by as little
    assert np.max(np.abs(a.current_a - b.current_a)) < 1e-4 * np.max(np.abs(b.current_a))
    flat = run(G, sched(G, G, G), ref, x0)
    assert np.array_equal(flat.current_a, run(G, None, ref, x0).current_a)


def test_crossing_a_point_is_bumpless():
    """A slow move across the middle point, where the gains' slope changes: the current command
    has no step there (its largest sample-to-sample change is the one of the move itself)."""
    s = sched(G.update(kpp=0.5 * G.kpp, kvp=0.6 * G.kvp), G, G.update(kpp=1.5 * G.kpp, kvp=1.4 * G.kvp))
    n = 8000
    ref = -2e-3 + 4e-3 * 0.5 * (1 - np.cos(np.pi * np.arange(n) / n))
    b = run(s.at(-2e-3), s, ref, -2e-3)
    du = np.abs(np.diff(b.current_a))
    cross = int(np.argmin(np.abs(b.position)))
    near = du[cross - 50:cross + 50].max()
    assert near <= 1.5 * np.percentile(du[n // 4:3 * n // 4], 99)


def test_driver_reads_writes_and_refuses_schedules(tmp_path):
    mem = tmp_path / "mem.json"
    s = sched(G.update(kpp=0.8 * G.kpp), G, G.update(kpp=1.2 * G.kpp))
    with SimulatedTNC640(MCU5X, realism=False, memory_file=mem) as sim:
        assert sim.read_schedule("Y") is None
        sim.write_schedule("Y", s)
        assert sim.read_schedule("Y").same(s) and sim.read_gains("Y").same(s.at(0.0))
        bad = sched(G, G, G.update(kpp=1000 * G.kpp))
        with pytest.raises(GainError):
            sim.write_schedule("Y", bad)
        assert sim.read_schedule("Y").same(s)              # nothing changed
    with SimulatedTNC640(MCU5X, realism=False, memory_file=mem) as sim:   # kept by the control
        assert sim.read_schedule("Y").same(s)
        sim.write_gains("Y", G)                              # one set: the schedule is off
        assert sim.read_schedule("Y") is None

"""The simulated TNC640 as a driver: gains, state, excitation, abort and rest."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared.driver import Driver, Recording
from machdr.shared.errors import DriverError, GainError
from machdr.shared.gains import Gains
from machdr.simulator.tnc640 import REST_HOLD_S, SimulatedTNC640

from tests.simulator.simhelp import MCU5X, with_axis


@pytest.fixture
def sim():
    with SimulatedTNC640(MCU5X, seed=7) as s:
        yield s


def test_is_a_driver(sim):
    assert isinstance(sim, Driver)
    assert sim.name == "sim-tnc640" and sim.machine is MCU5X
    assert sim.read_gains("x") == MCU5X.axes["X"].gains


def test_gain_write_reads_back(sim):
    new = Gains(kpp=60.0, kvp=12.0, kvi=500.0)
    sim.write_gains("Y", new)
    assert sim.read_gains("Y") == new
    assert sim.read_state("Y").gains == new


class _Loose:  # gains as any object with the three attributes (bypasses pydantic)
    def __init__(self, kpp, kvp, kvi):
        self.kpp, self.kvp, self.kvi = kpp, kvp, kvi


@pytest.mark.parametrize("bad", [
    dict(kpp=math.nan, kvp=10.0, kvi=1000.0),
    dict(kpp=48.0, kvp=math.inf, kvi=1000.0),
    dict(kpp=0.0, kvp=10.0, kvi=1000.0),
    dict(kpp=48.0, kvp=10.0, kvi=-1.0),
    dict(kpp=48.0 * 101, kvp=10.0, kvi=1000.0),      # beyond 100x the file's gain
    dict(kpp=48.0, kvp=10.0 * 0.009, kvi=1000.0),    # below 0.01x
    dict(kpp="fast", kvp=10.0, kvi=1000.0),
])
def test_gain_write_rejects_and_changes_nothing(sim, bad):
    before = sim.read_gains("X")
    with pytest.raises(GainError):
        sim.write_gains("X", _Loose(**bad))
    assert sim.read_gains("X") == before


def test_gain_bounds_from_the_machine_file():
    m = with_axis(MCU5X, "Z", bounds={"kpp": (20.0, 80.0), "kvp": None, "kvi": None})
    with SimulatedTNC640(m) as s:
        s.write_gains("Z", Gains(kpp=80.0, kvp=8.0, kvi=800.0))
        with pytest.raises(GainError, match="kpp"):
            s.write_gains("Z", Gains(kpp=81.0, kvp=8.0, kvi=800.0))
        assert s.read_gains("Z").kpp == 80.0


def test_recording_fields(sim):
    cmd = np.sin(np.linspace(0, 20, 3000))
    rec = sim.excite("X", "velocity", cmd, block=700)
    assert isinstance(rec, Recording) and not rec.aborted and len(rec) == 3000
    for series in (rec.speed_rad_s, rec.position, rec.current_a, rec.following_error):
        assert series.shape == (3000,) and np.all(np.isfinite(series))
    np.testing.assert_array_equal(rec.command, cmd)
    # velocity mode: reference = start + R·∫ω_cmd; the recorded error is against it
    r = MCU5X.axes["X"].r_m_rad
    ref = rec.extra["start_position"] + r * np.r_[0.0, np.cumsum(cmd)[:-1]] / sim.sample_rate_hz
    np.testing.assert_allclose(rec.following_error, ref - rec.position, atol=1e-12)


def test_position_is_kept_between_calls(sim):
    step = np.r_[np.linspace(0, 1e-3, 2000), np.full(3000, 1e-3)]
    rec = sim.excite("Y", "position", step)
    assert rec.position[-1] == pytest.approx(1e-3, abs=2e-6)
    assert sim.read_state("Y").position == pytest.approx(1e-3, abs=2e-6)
    rec = sim.excite("Y", "position", np.zeros(2000))       # relative: holds where it is
    assert rec.extra["start_position"] == pytest.approx(1e-3)
    assert np.all(np.abs(rec.position - 1e-3) < 2e-6)


def test_check_aborts_and_axis_comes_to_rest(sim):
    seen = []

    def check(block: Recording) -> str | None:
        seen.append(len(block))
        return "vibration too high" if len(seen) == 3 else None

    rec = sim.excite("Z", "velocity", np.full(20_000, 5.0), check=check, block=1000)
    assert rec.aborted and rec.reason == "vibration too high"
    assert len(rec) == 3000 and rec.command.size == 3000 and seen == [1000, 1000, 1000]
    assert rec.speed_rad_s[-1] == pytest.approx(5.0, rel=0.05)   # was moving when stopped
    state = sim.read_state("Z")
    assert state.state == "idle"
    assert abs(state.speed_rad_s) < 0.1                           # one count/Ts at most
    # and it stays put: a zero position excitation afterwards does not move it
    rec2 = sim.excite("Z", "position", np.zeros(2000))
    assert np.ptp(rec2.position) < 1e-6


def test_stop_from_the_check(sim):
    rec = sim.excite("A", "velocity", np.full(10_000, 0.5),
                     check=lambda b: sim.stop("A"), block=2000)
    assert rec.aborted and rec.reason == "stop requested" and len(rec) == 2000
    assert abs(sim.read_state("A").speed_rad_s) < 0.1


def test_check_raising_still_brings_to_rest(sim):
    def check(block):
        raise RuntimeError("sensor lost")

    with pytest.raises(RuntimeError, match="sensor lost"):
        sim.excite("C", "velocity", np.full(5000, 2.0), check=check)
    state = sim.read_state("C")
    assert state.state == "idle" and abs(state.speed_rad_s) < 0.1


def test_following_error_trip(sim):
    rec = sim.excite("X", "position", np.full(5000, 0.05))       # a 50 mm step
    assert rec.aborted and rec.reason.startswith("following error limit exceeded")
    assert len(rec) < 5000
    state = sim.read_state("X")
    assert state.state == "fault" and abs(state.speed_rad_s) < 0.1


def test_track_absolute_and_relative(sim):
    rec = sim.track("Y", np.full(3000, 2e-4), relative=False)
    assert rec.position[-1] == pytest.approx(2e-4, abs=2e-6)
    moved = sim.follow("Y", np.zeros(1000))
    assert np.all(np.abs(moved) < 2e-6)


def test_seeded_noise_reproducible():
    cmd = np.full(2000, 1.0)
    runs = []
    for seed in (1, 1, 2):
        with SimulatedTNC640(MCU5X, seed=seed) as s:
            runs.append(s.excite("X", "velocity", cmd).current_a)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_realism_off_is_noise_free():
    with SimulatedTNC640(MCU5X, realism=False) as s:
        rec = s.excite("X", "position", np.zeros(int(REST_HOLD_S * 1e4)))
    assert np.all(rec.position == 0.0) and np.all(rec.current_a == 0.0)


@pytest.mark.parametrize("call", [
    lambda s: s.read_state("W"),
    lambda s: s.excite("X", "torque", np.zeros(10)),
    lambda s: s.excite("X", "velocity", np.array([0.0, np.nan])),
    lambda s: s.excite("X", "velocity", np.zeros((2, 3))),
    lambda s: s.excite("X", "velocity", np.zeros(10), block=0),
])
def test_bad_requests_raise_driver_error(sim, call):
    with pytest.raises(DriverError):
        call(sim)


def test_closed_driver_refuses():
    s = SimulatedTNC640(MCU5X)
    s.close()
    s.close()   # idempotent
    with pytest.raises(DriverError, match="closed"):
        s.read_gains("X")


FF = dict(vel_ff=1.0, acc_ff=0.005, vis_ff=0.1, coulomb_ff=0.5, ff_time_s=0.002,
          filters=[{"type": "notch", "freq_hz": 61.0, "bandwidth_hz": 20.0, "depth_db": -20.0},
                   {"type": "lowpass", "freq_hz": 900.0, "damping": 0.7}])


def test_feedforward_and_filters_are_parameters_kept_in_the_memory(tmp_path):
    mem = tmp_path / "tnc.json"
    new = MCU5X.axes["Y"].gains.update(**FF)
    with SimulatedTNC640(MCU5X, memory_file=mem) as s:
        s.write_gains("Y", new)
        assert s.read_gains("Y") == new and s.read_gains("Y").same(new)
        rec = s.track("Y", np.linspace(0, 1e-3, 2000))     # runs with them
        assert not rec.aborted
    with SimulatedTNC640(MCU5X, memory_file=mem) as s:      # a restart keeps every setting
        assert s.read_gains("Y") == new
        assert s.read_gains("X") == MCU5X.axes["X"].gains


@pytest.mark.parametrize("bad,name", [
    (dict(vel_ff=1.5), "vel_ff"),
    (dict(ff_time_s=0.2), "ff_time_s"),
    (dict(acc_ff=10.0), "acc_ff"),
    (dict(filters=[{"type": "notch", "freq_hz": 4000.0, "bandwidth_hz": 100.0, "depth_db": -20.0}]),
     "freq_hz"),      # above 0.45 x Nyquist at 10 kHz
    (dict(filters=[{"type": "notch", "freq_hz": 61.0, "bandwidth_hz": 20.0, "depth_db": -60.0}]),
     "depth_db"),
    (dict(filters=[{"type": "lowpass", "freq_hz": 900.0, "damping": 0.7}] * 5), "filters"),
])
def test_an_invalid_setting_is_refused_and_changes_nothing(sim, bad, name):
    before = sim.read_gains("Y")

    class Loose:   # bypasses the type's own validation, as a driver call from anywhere might
        kpp, kvp, kvi = before.kpp, before.kvp, before.kvi
    for k, v in bad.items():
        setattr(Loose, k, v)
    with pytest.raises(GainError, match=name):
        sim.write_gains("Y", Loose())
    assert sim.read_gains("Y") == before

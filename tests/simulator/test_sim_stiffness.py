"""Position-dependent screw stiffness (plant.k_at) and a payload (plant.mt_payload_kg): the
simulator moves the table through K(x), and at each position it matches the analytic model of
``axis.at(position)``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared import machine, model
from machdr.shared.errors import ConfigError
from machdr.simulator import engine
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.simulator.simhelp import FS_HZ, MCU5X, TS_S, sine_fit, with_axis

Y = MCU5X.axes["Y"]
LO, HI = Y.travel_mm
MID = 0.5 * (LO + HI)
K_AT = [[LO, 0.7 * Y.plant.k], [MID, Y.plant.k], [HI, 1.3 * Y.plant.k]]   # ±30 % over the travel
VARIED = with_axis(MCU5X, "Y", plant={**Y.plant.model_dump(), "k_at": K_AT,
                                       "mt_payload_kg": (0.0, 400.0)})
FREQS_HZ = (30.0, 45.0, 54.0, 65.0, 80.0)    # around the table mode, where K shows


def measured(axis, position_m: float, freq_hz: float, payload_kg: float = 0.0) -> complex:
    """Steady-state speed/speed-command gain of a sine in the velocity loop at a position."""
    plant = engine.discretise(axis.at(payload_kg=payload_kg), TS_S)
    n_fit = int(round(max(1, round(0.2 * freq_hz)) / freq_hz * FS_HZ))
    n = int(0.6 * FS_HZ) + n_fit
    cmd = 1.0 * np.sin(2 * math.pi * freq_hz * np.arange(n) * TS_S)
    b = engine.run(plant, engine.Sensors(), axis.gains, engine.DriveLimits(),
                   engine.initial_state(plant, position_m), "velocity", cmd)
    return sine_fit(b.speed_rad_s[-n_fit:], freq_hz, start=n - n_fit)


def model_at(axis, freqs, position_m=None, payload_kg=0.0):
    d = model.Drive.from_axis(axis.at(position_m, payload_kg))
    return model.response(d, axis.gains, "velocity", True, 2 * math.pi * np.asarray(freqs))


def test_k_at_interpolates_and_is_constant_beyond_the_ends():
    p = VARIED.axes["Y"].plant
    assert p.k_at_m(MID * 1e-3) == pytest.approx(p.k)
    assert p.k_at_m(0.5e-3 * (MID + HI)) == pytest.approx(1.15 * p.k)
    assert p.k_at_m(2 * HI * 1e-3) == pytest.approx(1.3 * p.k)
    assert MCU5X.axes["Y"].plant.k_at_m(0.1) == MCU5X.axes["Y"].plant.k     # no k_at: k


@pytest.mark.parametrize("pos_mm", [LO + 20.0, MID, HI - 20.0])
def test_the_simulator_follows_the_model_at_each_position(pos_mm):
    ax = VARIED.axes["Y"]
    for f, h0 in zip(FREQS_HZ, model_at(ax, FREQS_HZ, pos_mm * 1e-3)):
        ratio = measured(ax, pos_mm * 1e-3, f) / h0
        assert abs(abs(ratio) - 1) < 0.01 and abs(math.degrees(np.angle(ratio))) < 1.0, (pos_mm, f, ratio)


def test_away_from_the_middle_the_nominal_model_is_wrong():
    """The same comparison against the mid-travel model fails near the ends: K(x) is simulated."""
    ax = VARIED.axes["Y"]
    pos = (HI - 20.0) * 1e-3
    def worst(h):   # largest complex relative error |H_sim/H_model - 1|
        return max(abs(measured(ax, pos, f) / h0 - 1) for f, h0 in zip(FREQS_HZ, h))
    assert worst(model_at(ax, FREQS_HZ)) > 0.04 > 4 * worst(model_at(ax, FREQS_HZ, pos))


def test_a_payload_is_added_to_the_table_mass():
    ax = VARIED.axes["Y"]
    for f, h0 in zip(FREQS_HZ[:3], model_at(ax, FREQS_HZ[:3], MID * 1e-3, payload_kg=300.0)):
        ratio = measured(ax, MID * 1e-3, f, payload_kg=300.0) / h0
        assert abs(abs(ratio) - 1) < 0.01, (f, ratio)


def test_the_driver_takes_a_payload_inside_the_machine_files_range():
    with SimulatedTNC640(VARIED, realism=False, payload_kg={"Y": 250.0}) as sim:
        assert sim._axes["Y"].axis.plant.mt == pytest.approx(Y.plant.mt + 250.0)
    for bad in ({"Y": 500.0}, {"Y": -1.0}, {"A": 10.0}, {"Q": 1.0}):
        with pytest.raises(ConfigError):
            SimulatedTNC640(VARIED, realism=False, payload_kg=bad)


@pytest.mark.parametrize("plant,msg", [
    ({"k_at": [[0.0, 1e8]]}, "at least two"),
    ({"k_at": [[100.0, 1e8], [0.0, 1e8]]}, "must increase"),
    ({"k_at": [[-500.0, 1e8], [500.0, 3e8]]}, "mid-travel"),
    ({"mt_payload_kg": [100.0, 10.0]}, "lo <= hi"),
])
def test_bad_support_points_are_refused_with_a_hint(plant, msg):
    data = MCU5X.model_dump()
    data["axes"]["Y"]["plant"].update(plant)
    with pytest.raises(ConfigError, match=msg):
        machine.parse(data, "<test>")


SCREW = {"diameter_mm": 34.0, "fixed": "one", "fixed_at_mm": LO - 100.0, "bearing_n_per_m": 1e9,
         "nut_n_per_m": 1e9}        # docs/machine.md's example: K from 3.96e8 to 1.76e8 N/m


def test_the_simulator_follows_k_from_the_screws_geometry():
    """plant.screw instead of k_at: the derived K(x) is the one the simulator moves through."""
    plant = {k: v for k, v in Y.plant.model_dump().items() if k != "k"}
    ax = with_axis(MCU5X, "Y", plant={**plant, "screw": SCREW}).axes["Y"]
    pos_m = (HI - 20.0) * 1e-3
    assert ax.at(pos_m).plant.k == pytest.approx(ax.plant.screw.axial_n_per_m(pos_m), rel=2e-4)
    freqs = (70.0, 95.0, 120.0)                  # around its table mode there (~87 Hz)
    sim = [measured(ax, pos_m, f) for f in freqs]
    for f, h, h0 in zip(freqs, sim, model_at(ax, freqs, pos_m)):
        assert abs(abs(h / h0) - 1) < 0.01 and abs(math.degrees(np.angle(h / h0))) < 1.0, (f, h / h0)
    # and the mid-travel model (K 36 % higher) is not it
    assert max(abs(h / h0 - 1) for h, h0 in zip(sim, model_at(ax, freqs))) > 0.04

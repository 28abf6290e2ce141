"""The simulated drive's current-setpoint filters and feedforward against the model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared import model
from machdr.shared.gains import Gains, Lowpass, Notch
from machdr.simulator import engine

from tests.simulator.simhelp import FS_HZ, MCU5X, TS_S, only_realism, sine_fit
from tests.simulator.test_sim_engine import FREQS_HZ, MAG_TOL, PHASE_TOL_DEG, measured

NOTCH = Notch(freq_hz=150.0, bandwidth_hz=60.0, depth_db=-20.0)


def _axis(name, **settings):
    ax = MCU5X.axes[name]
    return ax.model_copy(update={"gains": ax.gains.update(**settings)})


@pytest.mark.parametrize("name", ["Y", "A"])
def test_velocity_loop_with_a_notch_and_a_lowpass_matches_the_model(name):
    """Same tolerance as the three-gain comparison (test_sim_engine), up to fs/40 and at the
    notch: Tustin with prewarping puts each filter's freq_hz exactly where the model has it;
    elsewhere it warps frequency (2 % at 500 Hz for the 900 Hz lowpass, 1.1° there on A)."""
    filters = [NOTCH.model_dump(), Lowpass(freq_hz=900.0, damping=0.7).model_dump()]
    axis = _axis(name, filters=filters)
    freqs = sorted({*(f for f in FREQS_HZ if f <= FS_HZ / 40), NOTCH.freq_hz})
    h_model = model.response(model.Drive.from_axis(axis), axis.gains, "velocity", True,
                             2 * math.pi * np.array(freqs))
    plain = model.response(model.Drive.from_axis(axis), MCU5X.axes[name].gains, "velocity", True,
                           2 * math.pi * np.array(freqs))
    assert np.max(np.abs(h_model / plain - 1)) > 0.05     # the filters change this loop
    for f, h0 in zip(freqs, h_model):
        ratio = measured(axis, "velocity", f, 1.0) / h0
        assert abs(abs(ratio) - 1) < MAG_TOL, (name, f, abs(ratio))
        assert abs(math.degrees(np.angle(ratio))) < PHASE_TOL_DEG, (name, f, ratio)


def test_a_prewarped_notch_has_its_depth_at_its_frequency():
    ax = _axis("Y", filters=[NOTCH.model_dump()])
    b0, b1, b2, a1, a2 = engine.biquads(ax.gains, TS_S)[0]
    z = np.exp(1j * 2 * math.pi * NOTCH.freq_hz * TS_S)
    h = (b0 + b1 / z + b2 / z**2) / (1 + a1 / z + a2 / z**2)
    assert abs(h) == pytest.approx(10 ** (NOTCH.depth_db / 20), rel=1e-9)


def _tracked(axis, freq_hz, amp):
    plant = engine.discretise(axis, TS_S)
    n_fit = int(round(max(1, round(0.2 * freq_hz)) / freq_hz * FS_HZ))
    n = int(0.6 * FS_HZ) + n_fit
    cmd = amp * np.sin(2 * math.pi * freq_hz * np.arange(n) * TS_S)
    b = engine.run(plant, engine.Sensors(), axis.gains, engine.DriveLimits(),
                   engine.initial_state(plant), "position", cmd)
    return sine_fit(b.position[-n_fit:], freq_hz, start=n - n_fit) / amp


@pytest.mark.parametrize("name", ["Y", "A"])
def test_position_sine_with_feedforward_follows_the_models_tracking_response(name):
    """T = x/x_ref with velocity and acceleration feedforward (smoothed): measured within the
    three-gain comparison's tolerance (the drive's central differences and Tustin smoothing
    have no phase error; their magnitude is within 0.1 % below 50 Hz), and the following error
    1 - T within 10 % and 3° where it is above 1 %."""
    ax = MCU5X.axes[name]
    je = ax.plant.jm + ((ax.plant.mt or 0.0) * ax.r_m_rad**2 if ax.kind == "linear" else 0.0)
    axis = _axis(name, vel_ff=1.0, acc_ff=je / ax.kt, ff_time_s=0.001)
    d = model.Drive.from_axis(axis)
    freqs = (1.0, 5.0, 20.0, 50.0)
    t_model = model.tracking(d, axis.gains, 2 * math.pi * np.array(freqs))
    t_fb = model.position_closed(d, axis.gains, 2 * math.pi * np.array(freqs))
    amp = 1e-4 if ax.kind == "linear" else 1e-3
    for f, t0, tfb in zip(freqs, t_model, t_fb):
        t = _tracked(axis, f, amp)
        ratio = t / t0
        assert abs(abs(ratio) - 1) < MAG_TOL, (name, f, abs(ratio))
        assert abs(math.degrees(np.angle(ratio))) < PHASE_TOL_DEG, (name, f, ratio)
        if f <= 20:   # (at 50 Hz it excites Y's table mode, |T| = 14 dB: model and drive agree)
            assert abs(1 - t0) < 0.5 * abs(1 - tfb)         # the feedforward helps here
        if abs(1 - t0) > 0.01:
            e = (1 - t) / (1 - t0)
            assert abs(abs(e) - 1) < 0.1 and abs(math.degrees(np.angle(e))) < 3, (name, f, e)


def test_velocity_feedforward_removes_the_ramp_following_error():
    """A ramp at v: following error v/Kpp without feedforward, about zero with vel_ff = 1."""
    ax = MCU5X.axes["Y"]
    v = 0.05      # m/s
    n = int(1.0 * FS_HZ)
    ramp = v * np.arange(n) * TS_S
    out = {}
    for vff in (0.0, 1.0):
        axis = _axis("Y", vel_ff=vff)
        plant = engine.discretise(axis, TS_S)
        b = engine.run(plant, engine.Sensors(), axis.gains, engine.DriveLimits(),
                       engine.initial_state(plant), "position", ramp)
        out[vff] = float(np.mean(b.following_error[-1000:]))
    assert out[0.0] == pytest.approx(v / ax.gains.kpp, rel=0.02)
    assert abs(out[1.0]) < 0.01 * out[0.0]


def _reversal_spike(name: str, friction: float, coulomb_ff: float, k_factor: float = 1.0,
                    realism: dict | None = None) -> float:
    """Largest |following error with friction − following error without| over the last of three
    periods of x_ref = A(1 − cos ωt) (m or rad): the spike the friction leaves at the two
    reversals. ``coulomb_ff`` may be negative (a wrong sign, which a machine file refuses)."""
    m = only_realism(MCU5X, name, coulomb_friction=friction, **(realism or {}))
    ax = m.axes[name]
    if k_factor != 1.0:
        ax = ax.model_copy(update={"plant": ax.plant.model_copy(update={"k": k_factor * ax.plant.k})})
    amp, f_hz = (0.01, 1.59) if ax.kind == "linear" else (math.radians(5.0), 0.5)
    n = int(3 * FS_HZ / f_hz)
    ref = amp * (1 - np.cos(2 * math.pi * f_hz * np.arange(n) / FS_HZ))
    plant = engine.discretise(ax, TS_S)
    ff = Gains.model_construct(**{**dict(ax.gains), "coulomb_ff": coulomb_ff})
    fe = []
    for sens, g in ((engine.sensors(ax, TS_S), ff), (engine.Sensors(), ax.gains)):
        b = engine.run(plant, sens, g, engine.DriveLimits(), engine.initial_state(plant),
                       "position", ref)
        fe.append(b.following_error[-int(FS_HZ / f_hz):])
    return float(np.max(np.abs(fe[0] - fe[1])))


def _coulomb_a(name: str, friction: float) -> float:
    ax = MCU5X.axes[name]
    return friction * (ax.r_m_rad if ax.kind == "linear" else 1.0) / ax.kt


@pytest.mark.parametrize("name,friction,k_factor", [("A", 50.0, 1.0), ("C", 2.0, 1.0),
                                                    ("X", 100.0, 1000.0), ("Y", 100.0, 1000.0)])
def test_coulomb_feedforward_cancels_friction_the_motor_feels(name, friction, k_factor):
    """Friction on the motor (rotary axes) or behind a rigid coupling (k × 1000): the right
    coulomb_ff (R·Fc/kt) removes >= 5x of the reversal spike, the wrong sign doubles it.
    Measured: A 12x, C 10x. With the sign of the reference speed (before) 1.0x and 0.9x: the
    reference reverses one position-loop lag (≈ 1/Kpp) before the axis does."""
    c = _coulomb_a(name, friction)
    none, right, wrong = (_reversal_spike(name, friction, s * c, k_factor) for s in (0.0, 1.0, -1.0))
    assert none > 0.0 and right < none / 5, (none, right)
    assert wrong > 1.5 * none, (none, wrong)


def test_coulomb_feedforward_does_not_remove_the_table_side_spike():
    """On the MCU-5X's Y the friction acts on the table behind a screw of stiffness k: at the
    reversal the table springs back by 2Fc/k and rings at the table mode; the motor current can
    not undo that (the velocity loop holds the motor), so the spike stays (1.0 um at 20 N, 1.76 ×
    2Fc/k). What the Coulomb current can remove is the small motor-side part."""
    ax = MCU5X.axes["Y"]
    none, right = (_reversal_spike("Y", 20.0, s * _coulomb_a("Y", 20.0)) for s in (0.0, 1.0))
    assert 1.0 < none / (2 * 20.0 / ax.plant.k) < 2.5
    assert right == pytest.approx(none, rel=0.1)


def test_coulomb_feedforward_is_off_at_standstill():
    """Holding still, the speed's sign is noise: no Coulomb current then (no chatter)."""
    axis = _axis("A", coulomb_ff=2.0)
    plant = engine.discretise(axis, TS_S)
    sens = engine.sensors(axis, TS_S)
    rng = np.random.default_rng(1)
    b = engine.run(plant, sens, axis.gains, engine.DriveLimits(), engine.initial_state(plant),
                   "position", np.zeros(5000), rng)
    assert np.max(np.abs(b.current_a)) < 0.5

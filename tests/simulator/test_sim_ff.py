"""The simulated drive's current-setpoint filters and feedforward against the model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared import model
from machdr.shared.gains import Lowpass, Notch
from machdr.simulator import engine

from tests.simulator.simhelp import FS_HZ, MCU5X, TS_S, sine_fit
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


def test_coulomb_feedforward_is_the_sign_of_the_reference_speed():
    """With the loops' gains tiny the current is the feedforward alone: ±coulomb_ff."""
    axis = _axis("A", coulomb_ff=2.0)
    axis = axis.model_copy(update={"gains": axis.gains.update(kpp=1e-9, kvp=1e-9, kvi=0.0)})
    plant = engine.discretise(axis, TS_S)
    ref = np.concatenate([np.linspace(0, 1e-3, 500), np.linspace(1e-3, 0, 500)[1:]])
    b = engine.run(plant, engine.Sensors(), axis.gains, engine.DriveLimits(),
                   engine.initial_state(plant), "position", ref)
    cur = b.current_a
    assert cur[200:480] == pytest.approx(2.0, rel=1e-3)
    assert cur[800:990] == pytest.approx(-2.0, rel=1e-3)

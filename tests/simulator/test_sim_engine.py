"""Engine: the sampled simulation against the analytic model, the delay split, realism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared import model
from machdr.simulator import engine

from tests.simulator.simhelp import FS_HZ, MCU5X, TS_S, only_realism, sine_fit, with_axis

# Up to fs/20 the sampled loop differs from the continuous model only by what sampling adds
# beyond the Ts/2 hold delay already in delay_s: the hold's sinc magnitude (< 0.5 % of the loop
# gain at 500 Hz), the backward-Euler integral's phase lead on the small integral term, and
# aliasing of the mechanics. Measured: <= 0.6 % and <= 0.3°; we allow 1 % and 1°. A Ts/2 error
# in the delay accounting would show as 9° at 500 Hz.
MAG_TOL, PHASE_TOL_DEG = 0.01, 1.0
FREQS_HZ = (1.0, 5.0, 20.0, 50.0, 120.0, 250.0, 500.0)
SETTLE_S, FIT_S = 0.6, 0.2


def measured(axis, loop: str, freq_hz: float, amplitude: float) -> complex:
    """Steady-state gain output/command of a sine through the realism-free engine."""
    plant = engine.discretise(axis, TS_S)
    n_fit = int(round(max(1, round(FIT_S * freq_hz)) / freq_hz * FS_HZ))
    n = int(SETTLE_S * FS_HZ) + n_fit
    cmd = amplitude * np.sin(2 * math.pi * freq_hz * np.arange(n) * TS_S)
    b = engine.run(plant, engine.Sensors(), axis.gains, engine.DriveLimits(),
                   engine.initial_state(plant), loop, cmd)
    y = b.speed_rad_s if loop == "velocity" else b.position
    return sine_fit(y[-n_fit:], freq_hz, start=n - n_fit) / amplitude


@pytest.mark.parametrize("loop", model.LOOPS)
@pytest.mark.parametrize("name", list(MCU5X.axes))
def test_matches_analytic_model(name, loop):
    axis = MCU5X.axes[name]
    h_model = model.response(model.Drive.from_axis(axis), axis.gains,
                             loop, True, 2 * math.pi * np.array(FREQS_HZ))
    amp = 1.0 if loop == "velocity" else 1e-4
    for f, h0 in zip(FREQS_HZ, h_model):
        ratio = measured(axis, loop, f, amp) / h0
        assert abs(abs(ratio) - 1) < MAG_TOL, (name, loop, f, abs(ratio))
        assert abs(math.degrees(np.angle(ratio))) < PHASE_TOL_DEG, (name, loop, f, ratio)


def test_delay_accounting_is_visible():
    """The same comparison fails by several degrees if the hold's Ts/2 were not counted."""
    axis = MCU5X.axes["X"]
    wrong = model.Drive.from_axis(axis).replace(delay_s=axis.delay_s - TS_S / 2)
    h0 = model.response(wrong, axis.gains, "velocity", True,
                        2 * math.pi * np.array([500.0]))[0]
    err_deg = math.degrees(np.angle(measured(axis, "velocity", 500.0, 1.0) / h0))
    assert err_deg < -5.0


def test_delay_split():
    assert engine.split_delay(2e-4, 1e-4) == (1, pytest.approx(0.5e-4))
    assert engine.split_delay(0.5e-4, 1e-4) == (0, 0.0)           # exactly the hold
    assert engine.split_delay(0.0, 1e-4) == (0, 0.0)              # clipped, cannot be shorter
    d, frac = engine.split_delay(3.3e-4, 1e-4)
    assert d == 2 and frac == pytest.approx(0.8e-4)


def test_split_step_adds_up_to_the_whole_step():
    """Γa + Γb is the plain one-step ZOH input matrix: the split only moves the switch time."""
    axis = MCU5X.axes["Y"]
    p = engine.discretise(axis, TS_S)
    a, bu, _ = engine.continuous(axis)
    _, gamma = engine.zoh(a, bu, TS_S)
    assert p.delay_frac_s == pytest.approx(0.5e-4)
    np.testing.assert_allclose(p.gamma_a + p.gamma_b, gamma, rtol=1e-10, atol=1e-15)
    assert np.all(np.abs(p.gamma_a) > 0) == np.all(np.abs(gamma) > 0)


def _hold(m, name: str, loop: str, command, realism=True, seed=1):
    axis = m.axes[name]
    plant = engine.discretise(axis, TS_S)
    s = engine.sensors(axis, TS_S, realism)
    rng = np.random.default_rng(seed)
    return engine.run(plant, s, axis.gains, engine.limits(axis), engine.initial_state(plant),
                      loop, np.asarray(command, float), rng), s


@pytest.mark.parametrize("name", ["X", "A"])
def test_quantisation_visible(name):
    axis = MCU5X.axes[name]
    cmd = 2.0 * np.sin(2 * math.pi * 3.0 * np.arange(5000) * TS_S)
    b, s = _hold(MCU5X, name, "velocity", cmd)
    q_pos = axis.realism.scale_resolution_nm * 1e-9 if axis.kind == "linear" \
        else 2 * math.pi / axis.realism.encoder_counts_per_rev
    assert s.pos_quant == pytest.approx(q_pos)
    for series, q in ((b.position, q_pos), (b.speed_rad_s, s.speed_quant_rad_s)):
        steps = series / q
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
        assert np.unique(np.round(steps)).size > 10          # moving, so many levels
    b0, _ = _hold(MCU5X, name, "velocity", cmd, realism=False)
    assert not np.allclose(b0.speed_rad_s / s.speed_quant_rad_s,
                           np.round(b0.speed_rad_s / s.speed_quant_rad_s), atol=1e-6)


@pytest.mark.parametrize("field, value, measured, rel", [
    ("position_noise_nm", 50.0, "position", 0.05),
    ("current_noise_a", 0.02, "current_a", 0.05),
    ("speed_noise_rad_s", 0.01, "speed_rad_s", 0.2),
])
def test_noise_levels_as_configured(field, value, measured, rel):
    """Velocity loop, position loop open: position and current noise do not feed back, so the
    difference to a noise-free run is the noise itself; speed noise comes back through S(z),
    which is ≈ 1 over most of the band (hence the wider tolerance)."""
    m = only_realism(MCU5X, "Y", **{field: value})
    cmd = np.full(20000, 1.0)
    noisy, _ = _hold(m, "Y", "velocity", cmd)
    clean, _ = _hold(MCU5X, "Y", "velocity", cmd, realism=False)
    sigma = value * (1e-9 if field == "position_noise_nm" else 1.0)
    diff = getattr(noisy, measured) - getattr(clean, measured)
    assert np.std(diff) == pytest.approx(sigma, rel=rel)


@pytest.mark.parametrize("name", ["X", "C"])
def test_coulomb_friction_costs_its_current(name):
    """At constant speed the drive needs Fc·R/kt more current, with the sign of the motion."""
    axis = MCU5X.axes[name]
    fc = 20.0 if axis.kind == "linear" else 2.0
    m = only_realism(MCU5X, name, coulomb_friction=fc)
    for speed in (3.0, -3.0):
        cmd = np.full(10000, speed)
        fr, _ = _hold(m, name, "velocity", cmd)
        free, _ = _hold(MCU5X, name, "velocity", cmd, realism=False)
        extra_a = np.mean(fr.current_a[-2000:] - free.current_a[-2000:])
        assert extra_a == pytest.approx(math.copysign(fc * axis.r_m_rad / axis.kt, speed),
                                        rel=0.02)


@pytest.mark.parametrize("fc", [20.0, 200.0, 2000.0])
def test_friction_is_a_sharp_switch_and_stable_at_any_level(fc):
    """The tanh's width is physical (10 um/s on a table), far below what an explicit step could
    take at these levels (Fc·Ts/(Mt·v_eps) up to 80): the linearly implicit step stays stable
    through reversals, and already at 1 mm/s the friction costs its full Coulomb current."""
    axis = MCU5X.axes["X"]
    assert engine.friction_v_eps(axis, TS_S) == 1e-5
    assert fc * TS_S / (axis.plant.mt * 1e-5) > 0.7          # an explicit step would chatter
    m = only_realism(MCU5X, "X", coulomb_friction=fc)
    t = np.arange(20000) * TS_S
    rev, _ = _hold(m, "X", "velocity", 2.0 * np.sin(2 * math.pi * 2.0 * t))   # eight reversals
    assert np.all(np.isfinite(rev.speed_rad_s)) and np.max(np.abs(rev.speed_rad_s)) < 4.0
    slow = 1e-3 / axis.r_m_rad                                 # 1 mm/s of table speed
    fr, _ = _hold(m, "X", "velocity", np.full(10000, slow))
    free, _ = _hold(MCU5X, "X", "velocity", np.full(10000, slow), realism=False)
    extra_a = np.mean(fr.current_a[-2000:] - free.current_a[-2000:])
    assert extra_a == pytest.approx(fc * axis.r_m_rad / axis.kt, rel=0.02)


def test_current_limit_and_anti_windup():
    """A speed step the drive cannot reach: the current stays at the limit and, thanks to the
    clamped integral, the speed does not overshoot much when the command is reached."""
    axis = with_axis(MCU5X, "C", current_limit_a=5.0).axes["C"]
    plant = engine.discretise(axis, TS_S)
    cmd = np.full(100_000, 20.0)      # 2.8 rad/s² at the limit: about 7 s to get there
    b = engine.run(plant, engine.Sensors(), axis.gains, engine.DriveLimits(current_a=5.0),
                   engine.initial_state(plant), "velocity", cmd)
    assert b.n_done == cmd.size
    assert np.max(np.abs(b.current_a)) <= 5.0 + 1e-9
    assert np.mean(np.abs(b.current_a[:60_000]) > 4.99) > 0.99  # saturated while accelerating
    assert np.max(b.speed_rad_s) < 1.10 * 20.0                  # wound-up PI would overshoot far
    assert b.speed_rad_s[-1] == pytest.approx(20.0, rel=1e-3)


def test_trips_stop_the_block():
    axis = MCU5X.axes["Z"]
    plant = engine.discretise(axis, TS_S)
    state = engine.initial_state(plant)
    b = engine.run(plant, engine.Sensors(), axis.gains, engine.limits(axis), state,
                   "position", np.full(2000, 0.05))    # a 50 mm step: far past the 5 mm limit
    assert b.status == engine.FOLLOWING_ERROR and b.n_done == 1
    b = engine.run(plant, engine.Sensors(), axis.gains,
                   engine.DriveLimits(travel_lo=-1e-3, travel_hi=1e-3), state, "velocity",
                   np.full(20000, 20.0))
    assert b.status == engine.TRAVEL and 0 < b.n_done < 20000
    assert b.position[-1] > 1e-3


def test_block_by_block_equals_one_go():
    axis = MCU5X.axes["X"]
    plant = engine.discretise(axis, TS_S)
    s = engine.sensors(axis, TS_S)
    cmd = np.sin(np.arange(7000) * 0.01)
    one = engine.run(plant, s, axis.gains, engine.limits(axis), engine.initial_state(plant),
                     "velocity", cmd, np.random.default_rng(3))
    state, rng, parts = engine.initial_state(plant), np.random.default_rng(3), []
    for i in range(0, cmd.size, 1000):
        parts.append(engine.run(plant, s, axis.gains, engine.limits(axis), state, "velocity",
                                cmd[i:i + 1000], rng).speed_rad_s)
    # same state carried; noise drawn per block in the same order, so identical samples
    np.testing.assert_array_equal(np.concatenate(parts), one.speed_rad_s)

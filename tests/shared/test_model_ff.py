"""Current-setpoint filters and feedforward in the model (docs/model.md): analytic results, the
defaults reproduce the three-gain model exactly, and python-control agrees with filters in the
loop."""

import math

import control as ct
import numpy as np
import pytest

from machdr.shared import machine, margins, model
from machdr.shared.gains import GainArray, Gains, Lowpass, Notch
from machdr.shared.model import Drive

from .test_model import W, assert_frf_close, ct_plant

MCU = machine.load("mcu5x")
NOTCH = Notch(freq_hz=61.0, bandwidth_hz=20.0, depth_db=-20.0)
LOWPASS = Lowpass(freq_hz=800.0, damping=0.7)


def _f(filters, w):
    return model.setpoint_filter(Gains(kpp=1, kvp=1, kvi=0, filters=filters), 1j * np.asarray(w))


def test_a_notch_has_its_depth_at_its_frequency_and_unit_gain_far_away():
    wn = 2 * math.pi * NOTCH.freq_hz
    f = _f((NOTCH,), [wn, wn / 1000, wn * 1000])
    assert abs(f[0]) == pytest.approx(10 ** (NOTCH.depth_db / 20), rel=1e-12)
    assert abs(f[1]) == pytest.approx(1.0, abs=1e-5) and abs(f[2]) == pytest.approx(1.0, abs=1e-5)
    # the pole pair's -3 dB width: ζp = bandwidth/(2·freq) (a 0 dB deep notch is no filter)
    flat = Notch(freq_hz=61.0, bandwidth_hz=20.0, depth_db=0.0)
    np.testing.assert_allclose(_f((flat,), W), 1.0, rtol=1e-12)


def test_a_lowpass_has_its_textbook_gain_and_phase_at_its_natural_frequency():
    wn = 2 * math.pi * LOWPASS.freq_hz
    f = _f((LOWPASS,), [wn, wn / 1000])[0]
    assert abs(f) == pytest.approx(1 / (2 * LOWPASS.damping), rel=1e-12)
    assert math.degrees(np.angle(f)) == pytest.approx(-90.0, abs=1e-9)
    bw = Lowpass(freq_hz=800.0, damping=1 / math.sqrt(2))   # Butterworth: -3.01 dB at ωn
    assert 20 * math.log10(abs(_f((bw,), [wn])[0])) == pytest.approx(-3.0103, abs=1e-4)


@pytest.mark.parametrize("name", list(MCU.axes))
def test_everything_off_is_the_three_gain_model_bit_for_bit(name):
    ax = MCU.axes[name]
    d, g = Drive.from_axis(ax), ax.gains
    off = Gains(kpp=g.kpp, kvp=g.kvp, kvi=g.kvi, vel_ff=0.0, acc_ff=0.0, filters=())
    for loop in model.LOOPS:
        for closed in (False, True):
            np.testing.assert_array_equal(model.response(d, off, loop, closed, W),
                                          model.response(d, g, loop, closed, W))
        np.testing.assert_array_equal(model.char_poly(d, off, loop), model.char_poly(d, g, loop))
    np.testing.assert_array_equal(model.tracking(d, off, W), model.position_closed(d, g, W))


def _ct_loops_with_filter(ax, g):
    """(L_v, closed position loop) from python-control blocks with F between PI and current
    loop, no dead time."""
    g_w, g_x = ct_plant(ax)
    wc = 2 * math.pi * ax.current_loop_hz
    f = ct.tf([1], [1])
    for flt in g.filters:
        num, den = flt.sections()
        f = f * ct.tf(list(reversed(num)), list(reversed(den)))
    fwd = ct.tf([g.kvp, g.kvi], [1, 0]) * f * ax.kt * ct.tf([1], [1 / wc, 1])
    lv = ct.minreal(fwd * g_w, verbose=False)
    scale = 1 / ax.r_m_rad if ax.kind == "linear" else 1.0
    lp = ct.minreal(g.kpp * scale * ct.feedback(fwd, g_w) * g_x, verbose=False)
    return lv, lp


@pytest.mark.parametrize("name", ["Y", "A"])
def test_python_control_agrees_with_filters_in_the_loops(name):
    ax = MCU.axes[name].model_copy(update={"delay_s": 0.0})
    g = ax.gains.update(filters=[NOTCH.model_dump(), LOWPASS.model_dump()])
    d = Drive.from_axis(ax)
    lv, lp = _ct_loops_with_filter(ax, g)
    assert_frf_close(model.velocity_open(d, g, W), lv(1j * W))
    assert_frf_close(model.position_open(d, g, W), lp(1j * W))
    for loop, L in (("velocity", lv), ("position", lp)):
        ours = margins.loop_metrics(d, g, loop)
        gm, pm, _, _ = ct.margin(L)
        if math.isfinite(gm):
            assert ours.gm_db == pytest.approx(20 * math.log10(gm), rel=2e-3, abs=1e-3)
        assert ours.pm_deg == pytest.approx(pm, rel=2e-3)
        assert ours.bw_hz == pytest.approx(ct.bandwidth(ct.feedback(L, 1)) / (2 * math.pi), rel=2e-3)
        want = np.sort_complex(ct.poles(ct.feedback(L, 1)))
        assert bool(ours.stable) == bool(np.all(want.real < 0))
    # the notch changes the loops: not the same metrics as without it
    assert margins.loop_metrics(d, g, "velocity").pm_deg != margins.loop_metrics(
        d, ax.gains, "velocity").pm_deg


def test_filter_poles_agree_with_python_control_across_a_stability_boundary():
    """A lowpass that is too slow destabilises the velocity loop; char_poly sees it as
    python-control does."""
    ax = MCU.axes["X"].model_copy(update={"delay_s": 0.0})
    d = Drive.from_axis(ax)
    ours, want = [], []
    for f_hz in np.geomspace(20, 2000, 12):
        g = ax.gains.update(filters=[{"type": "lowpass", "freq_hz": float(f_hz), "damping": 0.3}])
        ours.append(bool(model.stable(d, g, "velocity")))
        lv, _ = _ct_loops_with_filter(ax, g)
        want.append(bool(np.all(ct.poles(ct.feedback(lv, 1)).real < 0)))
    assert ours == want
    assert any(want) and not all(want)


def _slope(err, w):
    """Log-log slope of |err| between the frequencies w[0] and w[1]."""
    return math.log(abs(err[1]) / abs(err[0])) / math.log(w[1] / w[0])


def test_feedforward_drives_the_low_frequency_tracking_error_to_the_predicted_order():
    """Rigid axis: 1 - T ~ s/Kpp without feedforward; ~ s³ with vel_ff = 1 (the PI's integral
    removes one more order); ~ s⁴ adding acc_ff = Je/kt and vis_ff = Be/kt (what is left is the
    current loop's and the dead time's lag, s²·(1/ωc + T), through the loop gain)."""
    ax = MCU.axes["C"]     # rotary, rigid; a little damping so that vis_ff has work to do
    d, g = Drive.from_axis(ax).replace(bm=0.1), ax.gains
    w = np.array([0.5, 1.0])   # above Be/Je = 0.055 rad/s, below the loops' bandwidths
    je, be = ax.plant.jm / ax.kt, 0.1 / ax.kt
    cases = {1: g, 3: g.update(vel_ff=1.0), 4: g.update(vel_ff=1.0, acc_ff=je, vis_ff=be)}
    errs = {}
    for order, gg in cases.items():
        err = 1 - model.tracking(d, gg, w)
        errs[order] = abs(err[1])
        assert _slope(err, w) == pytest.approx(order, abs=0.05)
    assert errs[4] < errs[3] < errs[1]
    # without current loop and dead time the ideal feedforward is exact: T = 1
    ideal = d.replace(delay_s=0.0, current_loop_hz=1e12)
    t = model.tracking(ideal, cases[4], 2 * math.pi * np.geomspace(0.1, 100, 20))
    np.testing.assert_allclose(t, 1.0, atol=1e-6)


def test_smoothing_is_a_first_order_lag_on_the_feedforward_only():
    ax = MCU.axes["A"]
    d, g = Drive.from_axis(ax), ax.gains.update(vel_ff=1.0)
    smooth = g.update(ff_time_s=0.01)
    np.testing.assert_array_equal(model.velocity_closed(d, smooth, W), model.velocity_closed(d, g, W))
    t0, t1 = model.tracking(d, g, W), model.tracking(d, smooth, W)
    assert not np.allclose(t0, t1)
    np.testing.assert_allclose(model.ff_smoothing(smooth, np.array([1j / 0.01])), 1 / (1 + 1j))


def test_a_population_with_feedforward_broadcasts_like_single_evaluations():
    ax = MCU.axes["Y"]
    d = Drive.from_axis(ax)
    vff = np.array([0.0, 0.5, 1.0])
    pop = GainArray(ax.gains.kpp, ax.gains.kvp, ax.gains.kvi, vel_ff=vff, filters=(NOTCH,))
    t = model.tracking(d, pop, W)
    for i, v in enumerate(vff):
        np.testing.assert_allclose(t[i], model.tracking(d, pop.at(i), W), rtol=1e-12)
        assert pop.at(i).vel_ff == v and pop.at(i).filters == (NOTCH,)

"""The analytic model against python-control built independently from the matrix equations."""

import math

import control as ct
import numpy as np
import pytest

from machdr.shared import machine, margins, model
from machdr.shared.gains import GainArray
from machdr.shared.model import Drive

MCU = machine.load("mcu5x")
W = 2 * math.pi * np.geomspace(0.5, 4000, 300)
# Below a millionth of a response's largest magnitude (-120 dB) an error changes no margin,
# bandwidth or fit, and no capture resolves it. There the comparison is absolute: the linear axes'
# position loops fall to |L| ~ 1e-9 at kHz, where python-control's state-space evaluation of the
# stiff two-mass model keeps only ~1e-3 relative precision, and which digits it keeps depends on
# the numpy/LAPACK build (control 0.10.2 + numpy 2.4.6 missed rtol=1e-3 on Y at 3.3-4 kHz).
FLOOR = 1e-6


def assert_frf_close(actual, desired, rtol=1e-3, floor=FLOOR):
    """``actual`` within ``rtol`` of ``desired``, or within ``floor`` times the largest |desired|."""
    desired = np.asarray(desired)
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=floor * np.max(np.abs(desired)))


def ct_plant(ax):
    """ω/τ and x/τ from M q'' + C q' + K q = [τ, 0] (coupled), built as a state-space system."""
    p, r = ax.plant, ax.r_m_rad
    if ax.kind == "rotary":
        g = ct.tf([1], [p.jm, p.bm])
        return g, g * ct.tf([1], [1, 0])
    M = np.diag([p.jm, p.mt])
    C = np.diag([p.bm, p.ct])
    K = np.array([[r * r * p.k, -r * p.k], [-r * p.k, p.k]])
    Mi = np.linalg.inv(M)
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-Mi @ K, -Mi @ C]])
    B = np.vstack([np.zeros((2, 1)), Mi @ np.array([[1.0], [0.0]])])
    sys = ct.ss(A, B, np.array([[0, 0, 1.0, 0], [0, 1.0, 0, 0]]), np.zeros((2, 1)))
    return sys[0, 0], sys[1, 0]


def ct_loops(ax, gains, delay=True):
    """(L_v, L_p) frequency responses on W from python-control blocks, exact dead time."""
    g_w, g_x = ct_plant(ax)
    wc = 2 * math.pi * ax.current_loop_hz
    pi_c = ct.tf([gains.kvp, gains.kvi], [1, 0])
    act = ax.kt * ct.tf([1], [1 / wc, 1])
    e = np.exp(-1j * W * ax.delay_s) if delay else 1.0
    fw = lambda s: s(1j * W)  # noqa: E731
    lv = fw(pi_c * act * g_w) * e
    vx = fw(pi_c * act * g_x) * e / (1 + lv)            # x (or θ) per ω_cmd
    scale = 1 / ax.r_m_rad if ax.kind == "linear" else 1.0
    lp = gains.kpp * scale * vx
    return lv, lp


def assert_loops_match(d, g, lv, lp):
    assert_frf_close(model.velocity_open(d, g, W), lv)
    assert_frf_close(model.position_open(d, g, W), lp)
    assert_frf_close(model.velocity_closed(d, g, W), lv / (1 + lv))
    assert_frf_close(model.position_closed(d, g, W), lp / (1 + lp))


@pytest.mark.parametrize("name", list(MCU.axes))
def test_open_and_closed_loops_match_python_control(name):
    ax = MCU.axes[name]
    lv, lp = ct_loops(ax, ax.gains)
    assert_loops_match(Drive.from_axis(ax), ax.gains, lv, lp)


# Each a few times the smallest change the comparison detects on these axes (0.1 % in inertia or
# gain, 0.02 % in stiffness or table mass, 0.04 % in dead time, 0.2 % in current-loop bandwidth).
PERTURBED = {
    "jm +0.3%": lambda d: d.replace(jm=d.jm * 1.003),
    "kt -0.3%": lambda d: d.replace(kt=d.kt * 0.997),
    "delay +0.1%": lambda d: d.replace(delay_s=d.delay_s * 1.001),
    "current loop +0.5%": lambda d: d.replace(current_loop_hz=d.current_loop_hz * 1.005),
    "k +0.1%": lambda d: d.replace(k=d.k * 1.001),
    "mt +0.1%": lambda d: d.replace(mt=d.mt * 1.001),
}
TABLE_ONLY = {"k +0.1%", "mt +0.1%"}   # a rotary axis has no table


@pytest.mark.parametrize("name,change", [(n, c) for n in ("Y", "A") for c in PERTURBED
                                         if MCU.axes[n].kind == "linear" or c not in TABLE_ONLY])
def test_the_loop_comparison_catches_a_slightly_wrong_model(name, change):
    """The absolute floor hides nothing physical: a model off by a fraction of a percent fails."""
    ax = MCU.axes[name]
    lv, lp = ct_loops(ax, ax.gains)
    wrong = PERTURBED[change](Drive.from_axis(ax))
    with pytest.raises(AssertionError, match="Not equal to tolerance"):
        assert_loops_match(wrong, ax.gains, lv, lp)


def test_population_broadcasts_like_single_evaluations():
    ax = MCU.axes["Y"]
    d = Drive.from_axis(ax).replace(k=np.array([5e7, 7e7, 9e7]))
    g = GainArray(kpp=np.array([[20.0], [40.0]]), kvp=10.0, kvi=1000.0)
    h = model.position_closed(d, g, W)
    assert h.shape == (2, 3, W.size)
    single = model.position_closed(Drive.from_axis(ax).replace(k=9e7), GainArray(40.0, 10.0, 1000.0), W)
    assert_frf_close(h[1, 2], single, rtol=1e-12, floor=1e-12)   # rounding only


def test_rigid_p_velocity_loop_has_first_order_bandwidth():
    """Rotary, P only, ideal current loop, no delay: Gv = a/(s + a), a = (Bm + kt·Kvp)/Jm."""
    d = Drive(kind="rotary", jm=2.0, bm=3.0, kt=1.5, current_loop_hz=1e9, delay_s=0.0)
    g = GainArray(kpp=1.0, kvp=40.0, kvi=0.0)
    m = margins.loop_metrics(d, g, "velocity", np.geomspace(0.01, 1e4, 400))
    a = (3.0 + 1.5 * 40.0) / 2.0
    dc = 60.0 / 63.0
    # |Gv| = dc / sqrt(1 + (w/a)^2)  → -3 dB (10^(-3/20)) at w = a·sqrt(10^0.3 - 1)
    assert m.bw_hz == pytest.approx(a * math.sqrt(10**0.3 - 1) / (2 * math.pi), rel=1e-6)
    assert m.peak_db == pytest.approx(20 * math.log10(dc), abs=1e-4)  # grid starts at 0.01 Hz
    wgc = math.sqrt((1.5 * 40.0) ** 2 - 3.0**2) / 2.0      # |L| = 1
    assert m.pm_deg == pytest.approx(180 - math.degrees(math.atan2(wgc * 2.0, 3.0)), rel=1e-6)
    assert m.gm_db == math.inf and bool(m.stable)


@pytest.mark.parametrize("kvi_scale,expect_peak", [(0.9, False), (1.1, True)])
def test_velocity_peak_boundary_of_rigid_pi(kvi_scale, expect_peak):
    """max|Gv| <= 1 for a rigid PI loop iff Bm² + 2·kt·(Bm·Kvp − Jm·Kvi) >= 0 (notes/model.md)."""
    jm, bm, kt, kvp = 0.5, 4.0, 2.0, 3.0
    kvi_edge = (bm**2 + 2 * kt * bm * kvp) / (2 * kt * jm)
    d = Drive(kind="rotary", jm=jm, bm=bm, kt=kt, current_loop_hz=1e9, delay_s=0.0)
    g = GainArray(kpp=1.0, kvp=kvp, kvi=kvi_scale * kvi_edge)
    m = margins.loop_metrics(d, g, "velocity", np.geomspace(1e-3, 1e4, 800))
    assert (m.peak_db > 1e-9) == expect_peak


@pytest.mark.parametrize("name", list(MCU.axes))
def test_margins_match_python_control(name):
    """Without dead time every response is rational, so python-control's margins are exact."""
    ax = MCU.axes[name].model_copy(update={"delay_s": 0.0})
    d, g = Drive.from_axis(ax), ax.gains
    g_w, g_x = ct_plant(ax)
    wc = 2 * math.pi * ax.current_loop_hz
    fwd = ct.tf([ax.gains.kvp, ax.gains.kvi], [1, 0]) * ax.kt * ct.tf([1], [1 / wc, 1])
    lv = ct.minreal(fwd * g_w, verbose=False)
    gv = ct.feedback(lv, 1)
    scale = 1 / ax.r_m_rad if ax.kind == "linear" else 1.0
    lp = ct.minreal(ax.gains.kpp * scale * ct.feedback(fwd, g_w) * g_x, verbose=False)
    for loop, L, T in (("velocity", lv, gv), ("position", lp, ct.feedback(lp, 1))):
        ours = margins.loop_metrics(d, g, loop)
        gm, pm, _, _ = ct.margin(L)
        if math.isfinite(gm):
            assert ours.gm_db == pytest.approx(20 * math.log10(gm), rel=2e-3, abs=1e-3)
        assert ours.pm_deg == pytest.approx(pm, rel=2e-3)
        assert ours.bw_hz == pytest.approx(ct.bandwidth(T) / (2 * math.pi), rel=2e-3)
        assert bool(ours.stable) == bool(np.all(ct.poles(ct.feedback(L, 1)).real < 0))


def test_stability_agrees_with_pade_closed_loop_poles():
    """Sweep Kvp over stable and unstable values and compare with python-control poles."""
    ax = MCU.axes["X"]
    kvps = np.geomspace(1, 400, 25)
    d = Drive.from_axis(ax)
    ours = model.stable(d, GainArray(kpp=48.0, kvp=kvps, kvi=100 * kvps), "velocity")
    g_w, _ = ct_plant(ax)
    num, den = ct.pade(ax.delay_s, 3)
    wc = 2 * math.pi * ax.current_loop_hz
    want = []
    for kvp in kvps:
        L = ct.tf([kvp, 100 * kvp], [1, 0]) * ax.kt * ct.tf([1], [1 / wc, 1]) * ct.tf(num, den) * g_w
        L = ct.minreal(L, verbose=False)  # cancel the rigid-body pole/zero pair at s = 0
        want.append(bool(np.all(ct.poles(ct.feedback(L, 1)).real < 0)))
    assert list(ours) == want
    assert any(want) and not all(want)   # the sweep crosses the stability boundary


def test_delay_is_visible_only_in_phase():
    ax = MCU.axes["Z"]
    d, g = Drive.from_axis(ax), ax.gains
    a = model.velocity_open(d, g, W)
    b = model.velocity_open(d.replace(delay_s=0.0), g, W)
    np.testing.assert_allclose(np.abs(a), np.abs(b), rtol=1e-12)
    np.testing.assert_allclose(a / b, np.exp(-1j * W * ax.delay_s), rtol=1e-12)


def test_two_mass_speed_response_is_exact():
    """N/Q against exact rational arithmetic of s·N/D (D the 2×2 determinant), no cancellation."""
    from fractions import Fraction as Fr

    ax = MCU.axes["X"]
    p, r = ax.plant, ax.r_m_rad
    for w in (0.3, 50.0, 2e4):
        s = complex(0, w)
        # (a + jb) products in exact fractions; s² = -w²
        ar, ai = Fr(r * r * p.k) - Fr(p.jm) * Fr(w) ** 2, Fr(p.bm) * Fr(w)
        br, bi = Fr(p.k) - Fr(p.mt) * Fr(w) ** 2, Fr(p.ct) * Fr(w)
        dr, di = ar * br - ai * bi - Fr(r * p.k) ** 2, ar * bi + ai * br
        nr, ni = -bi * Fr(w), br * Fr(w)          # s·B
        den = dr * dr + di * di
        exact = complex(float((nr * dr + ni * di) / den), float((ni * dr - nr * di) / den))
        n, q, _ = model.mechanics(Drive.from_axis(ax), np.array([s]))
        assert abs((n / q)[0] / exact - 1) < 1e-12


def test_unknown_loop_is_a_model_error():
    ax = MCU.axes["X"]
    with pytest.raises(Exception, match="unknown loop"):
        model.response(Drive.from_axis(ax), ax.gains, "current", True, W)

"""The circular test's pure figures against closed forms: a first-order axis, identical axes
(a circle of radius R·|T|), different axes (an ellipse), and glitches planted on a known path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared import circle

R = 10e-3                    # 10 mm
FEED = 6000 / 60e3           # 6000 mm/min in m/s
W = FEED / R                 # 10 rad/s


def first_order(wb: float, w: float = W) -> complex:
    return 1 / (1 + 1j * w / wb)


@pytest.mark.parametrize("wb", [5.0, 50.0, 500.0])
def test_first_order_axis_figures_in_closed_form(wb):
    """T = 1/(1 + s/ωb): |T| = 1/sqrt(1 + (ω/ωb)²), 1 − T = (jω/ωb)/(1 + jω/ωb)."""
    u = W / wb
    f = circle.axis_figures(first_order(wb), R)
    assert f["circle_radial_um"] == pytest.approx(1e6 * R * (1 - 1 / math.sqrt(1 + u * u)), rel=1e-12)
    assert f["following_um"] == pytest.approx(1e6 * R * u / math.sqrt(1 + u * u), rel=1e-12)


def test_omega_and_freq_from_feed():
    assert circle.omega_rad_s(R, FEED) == pytest.approx(10.0)
    assert circle.freq_hz(R, FEED) == pytest.approx(10 / (2 * math.pi))
    for bad in [(0.0, FEED), (-R, FEED), (R, 0.0), (math.inf, FEED), (R, math.nan)]:
        with pytest.raises(ValueError):
            circle.omega_rad_s(*bad)


def test_identical_axes_draw_a_circle_of_radius_r_abs_t():
    t = first_order(20.0)
    d = circle.model_deviation(t, t, R)
    expect = 1e6 * R * (abs(t) - 1)
    for k in ("max_radial_um", "min_radial_um", "mean_radial_um"):
        assert d[k] == pytest.approx(expect, rel=1e-9)
    assert d["roundness_um"] == pytest.approx(0, abs=1e-9)
    assert -d["min_radial_um"] == pytest.approx(circle.axis_figures(t, R)["circle_radial_um"])


def test_different_axes_draw_an_ellipse_of_radii_r_t1_and_r_t2():
    t1, t2 = 0.95 * np.exp(-0.3j), 0.90 * np.exp(-0.3j)     # same lag, different gain
    r_min, r_max = circle.model_radii(t1, t2, R)
    assert (r_min, r_max) == pytest.approx((0.90 * R, 0.95 * R), rel=1e-12)
    d = circle.model_deviation(t1, t2, R)
    assert d["max_radial_um"] == pytest.approx(-0.05 * R * 1e6)
    assert d["min_radial_um"] == pytest.approx(-0.10 * R * 1e6)
    assert d["roundness_um"] == pytest.approx(0.05 * R * 1e6)


@pytest.mark.parametrize("t1, t2", [(first_order(8.0), first_order(30.0)),
                                    (0.9 * np.exp(-0.2j), 1.02 * np.exp(-0.6j))])
def test_closed_form_radii_match_the_sampled_path(t1, t2):
    x, y = circle.model_path(t1, t2, R, 200_001)
    r = np.hypot(x, y)
    assert circle.model_radii(t1, t2, R) == pytest.approx((r.min(), r.max()), rel=1e-9)


def test_reference_and_deviation_of_the_commanded_circle():
    ref = circle.reference(R, 2.0, 5000, 10_000.0)
    assert np.allclose(ref[0], 0) and np.allclose(circle.radial_deviation(ref, R), 0, atol=1e-15)
    big = (ref - circle.centre(R)) * 1.001 + circle.centre(R)
    d = circle.deviation(big, R)
    assert d.max_radial_um == pytest.approx(10.0) and d.min_radial_um == pytest.approx(10.0)
    assert d.roundness_um == pytest.approx(0, abs=1e-6)
    assert [g.reversal_deg for g in d.glitches] == list(circle.QUADRANTS_DEG)
    assert [g.axis for g in d.glitches] == ["X", "Y", "X", "Y"]
    assert max(abs(g.height_um) for g in d.glitches) < 1e-6


def test_planted_glitches_are_found_on_an_ellipse():
    """An ellipse (the smooth part) plus a 3 µm spike 8° after each reversal: found, measured."""
    theta = np.linspace(0, 2 * math.pi, 20_000, endpoint=False)
    smooth = -40e-6 + 15e-6 * np.cos(2 * theta - 0.4)
    spike = sum(3e-6 * np.exp(-0.5 * (np.degrees(circle._offset(theta, math.radians(q + 8))) / 2) ** 2)
                for q in circle.QUADRANTS_DEG)
    r = R + smooth + spike
    pts = np.column_stack([r * np.cos(theta), r * np.sin(theta)]) + circle.centre(R)
    d = circle.deviation(pts, R, ("Y", "Z"))
    assert [g.axis for g in d.glitches] == ["Y", "Z", "Y", "Z"]
    for g in d.glitches:
        assert g.height_um == pytest.approx(3.0, abs=0.1)
        assert g.angle_deg == pytest.approx(g.reversal_deg + 8, abs=0.1)
    assert d.max_radial_um == pytest.approx(1e6 * np.max(smooth + spike))
    assert d.roundness_um == pytest.approx(1e6 * np.ptp(smooth + spike))


def test_a_spike_below_the_ripple_is_not_measured():
    """The measure's floor: a 0.1 µm spike on a 0.3 µm ripple of seven waves a revolution (what
    the MCU-5X's encoder speed quantisation leaves) reads as the ripple, not the spike."""
    theta = np.linspace(0, 2 * math.pi, 20_000, endpoint=False)
    ripple = 0.3e-6 * np.cos(7 * theta + 0.3)
    spike = sum(0.1e-6 * np.exp(-0.5 * (np.degrees(circle._offset(theta, math.radians(q + 5))) / 2) ** 2)
                for q in circle.QUADRANTS_DEG)
    r = R - 40e-6 + 15e-6 * np.cos(2 * theta - 0.4) + ripple + spike
    pts = np.column_stack([r * np.cos(theta), r * np.sin(theta)]) + circle.centre(R)
    heights = [abs(g.height_um) for g in circle.deviation(pts, R).glitches]
    assert max(heights) == pytest.approx(0.3, abs=0.08)

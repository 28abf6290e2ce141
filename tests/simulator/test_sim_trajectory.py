"""Trajectory tests against known answers: at steady state a circle through Gp(jω)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared import model
from machdr.shared.errors import MachdrError, UsageError
from machdr.shared.machine import Machine
from machdr.simulator import trajectory as tr
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.simulator.simhelp import FS_HZ, MCU5X, with_axis


def twin_x() -> Machine:
    """Y (and Z) made identical to X, no current limit: the linear, symmetric case."""
    x = MCU5X.axes["X"].model_dump()
    x["current_limit_a"] = None
    m = with_axis(MCU5X, "X", current_limit_a=None)
    for name in ("Y", "Z"):
        m = with_axis(m, name, **x)
    return m


def gp(axis, freq_hz: float) -> complex:
    return complex(model.position_closed(model.Drive.from_axis(axis),
                                         axis.gains,
                                         np.array([2 * math.pi * freq_hz]))[0])


@pytest.mark.parametrize("radius_m, freq_hz", [(1e-3, 8.0), (0.5e-3, 3.0)])
def test_circle_known_answer(radius_m, freq_hz):
    m = twin_x()
    with SimulatedTNC640(m, realism=False) as sim:
        e = tr.evaluate_circle(sim.follow, m, "XY", radius_m, freq_hz, periods=2)
    g = gp(m.axes["X"], freq_hz)
    amp = radius_m * abs(1 - g)
    for a in "XY":
        assert e.tracking_rmse[a] == pytest.approx(amp / math.sqrt(2), rel=0.01)
        assert e.tracking_max[a] == pytest.approx(amp, rel=0.01)
    contour = radius_m * (1 - abs(g))
    assert e.contour_rmse == pytest.approx(contour, rel=0.02)
    assert e.contour_max == pytest.approx(contour, rel=0.02)


def test_circle_with_realism_is_close_but_not_equal():
    m = twin_x()
    with SimulatedTNC640(m, realism=True) as sim:
        e = tr.evaluate_circle(sim.follow, m, "XY", 1e-3, 8.0, periods=2)
    g = gp(m.axes["X"], 8.0)
    assert e.tracking_rmse["X"] == pytest.approx(1e-3 * abs(1 - g) / math.sqrt(2), rel=0.05)
    assert e.contour_max > 1e-3 * (1 - abs(g)) * 1.001   # friction adds quadrant glitches


def test_harmonic_known_answer():
    m = with_axis(MCU5X, "A", current_limit_a=None)
    with SimulatedTNC640(m, realism=False) as sim:
        e = tr.evaluate_harmonic(sim.follow, m, "A", math.radians(5), 2.0, periods=2)
    amp = math.radians(5) * abs(1 - gp(m.axes["A"], 2.0))
    assert e.tracking_rmse["A"] == pytest.approx(amp / math.sqrt(2), rel=0.01)
    assert e.tracking_max["A"] == pytest.approx(amp, rel=0.01)
    assert math.isnan(e.contour_rmse)


def test_helix_contour_of_identical_axes():
    """In XY the helix is the circle (contour R(1−|Gp|) radially); Z's ramp lags by v/Kpp,
    which moves the point along the helix's axis, so the distance to the helix is at most
    the radial error and at least the radial error times the helix's slope factor."""
    m = twin_x()
    radius, f, pitch = 1e-3, 4.0, 0.5e-3
    with SimulatedTNC640(m, realism=False) as sim:
        e = tr.evaluate_helix(sim.follow, m, "XYZ", radius, f, pitch, periods=1)
    kpp = m.axes["Z"].gains.kpp
    assert e.tracking_max["Z"] == pytest.approx(pitch * f / kpp, rel=0.01)
    radial = radius * (1 - abs(gp(m.axes["X"], f)))
    assert e.contour_max <= radial * 1.01
    assert e.contour_rmse > 0.5 * radial


def test_path_error_known_geometry():
    t = np.linspace(0, 1, 2001)
    ref = np.column_stack([t, np.zeros_like(t)])
    act = ref + np.array([0.0, 3e-6])            # parallel offset, and lagging along the path
    act[:, 0] -= 0.01
    d = tr.path_error(act, ref, window=100, start=100)
    np.testing.assert_allclose(d, 3e-6, rtol=1e-9)
    ring = tr.helix(1e-3, 1.0, 2e-3, 4000, 1000.0)
    out = ring.copy()
    out[:, :2] = (ring[:, :2] + [1e-3, 0]) * 1.01 - [1e-3, 0]   # radius 1 % larger
    d = tr.path_error(out, ring, window=400, start=500)
    assert np.max(np.abs(d - 1e-5)) < 1e-6


def test_samples_whole_periods():
    n, n_eval = tr.samples(0.45, 8.0, 3, FS_HZ)
    assert n_eval == 3750 and (n - n_eval) % 1250 == 0 and (n - n_eval) / FS_HZ >= 0.45


def test_settle_time_from_the_slowest_pole():
    y = MCU5X.axes["Y"]
    t = tr.settle_time_s(y, y.gains)
    assert tr.SETTLE_RANGE_S[0] <= t <= tr.SETTLE_RANGE_S[1]
    slow = np.min(-model.poles(model.Drive.from_axis(y), y.gains,
                               "position").real)
    assert t == pytest.approx(tr.SETTLE_DECAYS / slow)


@pytest.mark.parametrize("plane, match", [("XA", "rotary"), ("XX", "twice"), ("X", "2 axes"),
                                         ("XQ", "no axis")])
def test_plane_checks(plane, match):
    with pytest.raises(MachdrError, match=match):
        tr.linear_axes(MCU5X, plane, 2)


def test_harmonic_needs_rotary():
    with pytest.raises(UsageError, match="linear"):
        tr.rotary_axis(MCU5X, "X")

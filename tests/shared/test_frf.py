"""Band averaging of H1 and the sub-band nodes that let a model be averaged the same way."""

from __future__ import annotations

import numpy as np

from machdr.shared import frf


def resonance(f_hz, fn_hz=150.0, zeta=0.01):
    """A lightly damped second-order mode: its peak is narrower (2ζ·fn = 3 Hz) than a band."""
    s, wn = 2j * np.pi * f_hz, 2 * np.pi * fn_hz
    return wn**2 / (s**2 + 2 * zeta * wn * s + wn**2)


def spectra(fb):
    """Noise-free spectra of a log sweep: input power falling as 1/f (time per bin of a sweep)."""
    suu = 1.0 / np.maximum(fb, 1e-3)
    h = resonance(fb)
    return suu, suu * np.abs(h) ** 2, suu * h


def test_nodes_reproduce_the_band_average_where_the_centre_does_not():
    fb = np.arange(0, 2000, 0.1)
    suu, syy, suy = spectra(fb)
    grid = np.geomspace(20.0, 400.0, 60)          # 5 % bands: wider than the 3 Hz peak
    est = frf.band_average(fb, suu, syy, suy, grid)
    at_centre = resonance(est.freq_hz)
    averaged = np.sum(resonance(est.nodes_hz) * est.node_w, axis=1)
    err_centre = np.max(np.abs(at_centre / est.h - 1))
    err_nodes = np.max(np.abs(averaged / est.h - 1))
    assert err_centre > 0.05              # the flattening that biased the damping
    assert err_nodes < err_centre / 5     # second order in the sub-band width
    np.testing.assert_allclose(est.node_w.sum(axis=1), 1.0, rtol=1e-12)


def test_nodes_lie_in_their_band_and_select_keeps_them_aligned():
    fb = np.arange(0, 500, 0.25)
    suu, syy, suy = spectra(fb)
    est = frf.band_average(fb, suu, syy, suy, np.geomspace(1.0, 200.0, 80))
    ratio = est.nodes_hz / est.freq_hz[:, None]
    assert np.all((ratio > 0.9) & (ratio < 1.1))
    keep = est.freq_hz > 50
    sub = est.select(keep)
    np.testing.assert_array_equal(sub.nodes_hz, est.nodes_hz[keep])
    np.testing.assert_array_equal(sub.node_w, est.node_w[keep])

"""Identification: reference systems with known answers, refusals of garbage, the optimisers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.cloud import identify as idf
from machdr.cloud import sweeps
from machdr.cloud import pso
from machdr.shared import machine, model
from machdr.shared.driver import Recording
from machdr.shared.frf import FRF
from machdr.shared.gains import Gains
from machdr.shared.model import Drive

M = machine.load("mcu5x")
F = np.geomspace(1.5, 600, 160)


def analytic(d: Drive, g: Gains, noise: float = 0.005, seed: int = 0) -> dict[str, FRF]:
    """Both closed-loop FRFs of d with multiplicative complex noise (known answer + noise)."""
    rng = np.random.default_rng(seed)
    out = {}
    for loop in model.LOOPS:
        h = model.response(d, g, loop, True, 2 * math.pi * F)
        h = h * (1 + noise * (rng.standard_normal(F.size) + 1j * rng.standard_normal(F.size)))
        out[loop] = FRF(F, h, np.full(F.size, 0.995))
    return out


@pytest.mark.parametrize("name", ["X", "Y", "Z"])
def test_linear_axis_with_mass_given_recovers_every_parameter(name):
    ax = M.axis(name)
    d, g = Drive.from_axis(ax), ax.gains
    res = idf.identify_axis(name, idf.Known.from_axis(ax, ax.plant.mt), g, analytic(d, g))
    p = ax.plant
    for k in ("jm", "k", "ct"):
        assert res.params[k] == pytest.approx(getattr(p, k), rel=0.01), k
    assert res.params["bm"] == pytest.approx(p.bm, rel=0.02)
    assert res.mt_source == "given"
    assert res.resonance_hz == pytest.approx(math.sqrt(p.k / p.mt) / (2 * math.pi), rel=0.005)
    assert res.fit_error < 0.02
    assert all(v is not None and v >= 0 for v in res.stderr.values())
    # the table mode comes with its uncertainty (a notch is designed robust to it)
    assert 0 < res.resonance_hz_stderr < 0.01 * res.resonance_hz
    assert 0 < res.damping_ratio_stderr < 0.5 * res.damping_ratio


def test_the_table_modes_uncertainty_grows_with_the_noise():
    ax = M.axis("Y")
    d, g = Drive.from_axis(ax), ax.gains
    known = idf.Known.from_axis(ax, ax.plant.mt)
    quiet, loud = (idf.identify_axis("Y", known, g, analytic(d, g, noise=n)) for n in (0.002, 0.02))
    assert loud.resonance_hz_stderr > 3 * quiet.resonance_hz_stderr


def test_linear_axis_without_mass_reports_effective_values_and_groups():
    ax = M.axis("X")
    d, g = Drive.from_axis(ax), ax.gains
    res = idf.identify_axis("X", idf.Known.from_axis(ax), g, analytic(d, g))
    p, r2 = ax.plant, ax.r_m_rad ** 2
    assert res.effective["jm"] == pytest.approx(p.jm + p.mt * r2, rel=0.01)
    assert res.effective["bm"] == pytest.approx(p.bm + p.ct * r2, rel=0.01)
    assert res.groups["k_mt"] == pytest.approx(p.k / p.mt, rel=0.01)
    assert res.groups["ct_mt"] == pytest.approx(p.ct / p.mt, rel=0.02)
    assert res.mt_source in ("fitted", "unknown")
    if res.mt_source == "unknown":
        assert res.params["mt"] is None and any("only K/Mt" in w for w in res.warnings)


def test_truth_does_not_leak_without_a_given_mass():
    """Changing the machine file's plant must not change what is identified from the same FRF."""
    ax = M.axis("Y")
    d, g = Drive.from_axis(ax), ax.gains
    frfs = analytic(d, g)
    other = ax.model_copy(update={"plant": ax.plant.model_copy(update={"mt": 1.0, "k": 1.0})})
    a = idf.identify_axis("Y", idf.Known.from_axis(ax), g, frfs)
    b = idf.identify_axis("Y", idf.Known.from_axis(other), g, frfs)
    assert a.effective["jm"] == b.effective["jm"] and a.groups == b.groups


@pytest.mark.parametrize("name", ["A", "C"])
def test_rotary_axis_rigid_model(name):
    ax = M.axis(name)
    d, g = Drive.from_axis(ax), ax.gains
    res = idf.identify_axis(name, idf.Known.from_axis(ax), g, analytic(d, g, noise=0.002))
    assert set(res.params) == {"jm", "bm"}
    assert res.params["jm"] == pytest.approx(ax.plant.jm, rel=0.01)
    if ax.plant.bm == 0:   # C: Bm = 0 is found at (or within its error of) zero
        assert res.params["bm"] <= 3 * res.stderr["bm"] + 1e-6
    else:
        assert res.params["bm"] == pytest.approx(ax.plant.bm, rel=0.1)


def test_dead_time_shows_in_the_phase():
    ax = M.axis("Z")
    d, g = Drive.from_axis(ax), ax.gains
    known = idf.Known.from_axis(ax, ax.plant.mt)
    ok = idf.identify_axis("Z", known, g, analytic(d, g))
    assert not any("dead time" in w for w in ok.warnings)
    res = idf.identify_axis("Z", known, g, analytic(d.replace(delay_s=ax.delay_s + 60e-6), g))
    assert any("dead time" in w for w in res.warnings)
    with pytest.raises(idf.IdentificationRefused, match="dead time"):
        idf.identify_axis("Z", known, g, analytic(d.replace(delay_s=ax.delay_s + 400e-6), g))


def test_pso_solver_agrees_with_least_squares():
    ax = M.axis("C")
    d, g = Drive.from_axis(ax), ax.gains
    frfs = analytic(d, g, noise=0.002)
    a = idf.identify_axis("C", idf.Known.from_axis(ax), g, frfs)
    b = idf.identify_axis("C", idf.Known.from_axis(ax), g, frfs, solver="pso",
                          pso_settings=dict(iterations=300))
    assert b.params["jm"] == pytest.approx(a.params["jm"], rel=1e-3)


# --- garbage in --------------------------------------------------------------------------------

def rec(command, output, loop="velocity", **kw) -> Recording:
    n = len(command)
    return Recording(axis="X", loop=loop, sample_rate_hz=10_000.0, command=np.asarray(command, float),
                     speed_rad_s=np.asarray(output, float), position=np.asarray(output, float),
                     current_a=np.zeros(n), following_error=np.zeros(n), **kw)


def chirp(n=20_000):
    t = np.arange(n) / 1e4
    return np.sin(2 * math.pi * (1 + 50 * t) * t)


def test_nan_is_refused():
    y = chirp()
    y[500] = np.nan
    with pytest.raises(idf.IdentificationRefused, match="NaN"):
        sweeps.frf_of(rec(chirp(), y))


def test_aborted_constant_and_clipped_recordings_are_refused():
    u = chirp()
    with pytest.raises(idf.IdentificationRefused, match="aborted"):
        sweeps.frf_of(rec(u, u, aborted=True, reason="following error"))
    with pytest.raises(idf.IdentificationRefused, match="constant"):
        sweeps.frf_of(rec(u, np.zeros_like(u)))
    with pytest.raises(idf.IdentificationRefused, match="clipped"):
        sweeps.frf_of(rec(u, np.clip(1.7 * u, -1, 1)))


def test_saturated_current_is_refused():
    u = chirp()
    r = rec(u, u)
    r.current_a = 40.0 * np.sign(u)
    with pytest.raises(idf.IdentificationRefused, match="limit"):
        sweeps.frf_of(r, current_limit_a=40.0)


def test_no_coherence_is_refused_never_a_model():
    rng = np.random.default_rng(1)
    frf = FRF(F, rng.standard_normal(F.size) + 1j * rng.standard_normal(F.size),
              rng.uniform(0.0, 0.3, F.size))
    ax = M.axis("X")
    with pytest.raises(idf.IdentificationRefused, match="coherence"):
        idf.identify_axis("X", idf.Known.from_axis(ax), ax.gains,
                          {"velocity": frf, "position": frf})


def test_noise_with_coherence_but_no_model_is_refused():
    rng = np.random.default_rng(2)
    frf = FRF(F, np.exp(1j * rng.uniform(-3, 3, F.size)) * rng.uniform(0.1, 3, F.size),
              np.full(F.size, 0.9))
    ax = M.axis("C")
    with pytest.raises(idf.IdentificationRefused, match="does not fit"):
        idf.identify_axis("C", idf.Known.from_axis(ax), ax.gains,
                          {"velocity": frf})


# --- optimisers --------------------------------------------------------------------------------

@pytest.mark.parametrize("opt", [pso.pso, pso.de])
def test_population_optimisers_find_a_shifted_minimum_inside_the_box(opt):
    centre = np.array([0.3, -1.2, 2.0])
    cost = lambda X: np.sum((X - centre) ** 2, axis=1) + 0.5 * np.sum(1 - np.cos(3 * (X - centre)), axis=1)  # noqa
    r = opt(cost, [-3, -3, -3], [3, 3, 3], seed=3, **({"iterations": 300} if opt is pso.pso else {"generations": 300}))
    assert np.allclose(r.x, centre, atol=1e-3)
    assert np.all(np.abs(r.x) <= 3)

"""K from the screw's geometry (plant.screw): the analytic formulas at known positions, the
series/parallel combination against a hand computation, the loader's errors, and that the derived
k_at is what Axis.at / k_at_m (the simulator's and the tuner's K(x)) give."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.shared import machine
from machdr.shared.errors import ConfigError
from machdr.shared.schedule import support_points_mm
from machdr.shared.screw import SUPPORT_POINTS, Screw

MCU5X = machine.load("mcu5x")
E = 2.1e11
D_M = 0.034
EA = E * math.pi * D_M**2 / 4                      # 1.9066e8 N
ONE = dict(diameter_mm=34.0, fixed="one", fixed_at_mm=-400.0, bearing_n_per_m=1e9, nut_n_per_m=1e9)
BOTH = dict(ONE, fixed="both", length_mm=800.0)    # bearings at -400 and +400 mm


def with_screw(screw: dict | None = None, **plant) -> machine.Machine:
    data = MCU5X.model_dump()
    p = data["axes"]["Y"]["plant"]
    p.pop("k")
    if screw is not None:
        p["screw"] = screw
    p.update(plant)
    return machine.parse(data, "<test>")


def test_one_end_fixed_shaft_is_ea_over_a():
    s = Screw(**ONE)
    assert s.ea_n == pytest.approx(EA, rel=1e-12)
    for a_m in (0.1, 0.4, 0.7):                       # nut a from the fixed bearing at -0.4 m
        assert s.shaft_n_per_m(-0.4 + a_m) == pytest.approx(EA / a_m, rel=1e-12)
    assert s.shaft_n_per_m(-0.4) == math.inf           # nut at the bearing: no shaft in between
    assert s.shaft_n_per_m(-0.5) == pytest.approx(EA / 0.1)   # the fixed end is the nearer one


def test_both_ends_fixed_shaft_is_softest_at_mid_span():
    s = Screw(**BOTH)
    x = np.linspace(-0.39, 0.39, 781)
    k = s.shaft_n_per_m(x)
    assert x[np.argmin(k)] == pytest.approx(0.0, abs=1e-12)
    assert k.min() == pytest.approx(4 * EA / 0.8, rel=1e-12)
    a = 0.2                                            # E·A·L/(a·(L−a))
    assert s.shaft_n_per_m(-0.4 + a) == pytest.approx(EA * 0.8 / (a * (0.8 - a)), rel=1e-12)


def test_series_and_parallel_against_a_hand_computation():
    kb, kn = 1e9, 1e9
    # one end fixed, nut 0.4 m out: shaft 4.767e8, then bearing and nut in series
    ks = EA / 0.4
    assert Screw(**ONE).axial_n_per_m(0.0) == pytest.approx(1 / (1 / ks + 1 / kb + 1 / kn), rel=1e-12)
    # both fixed, nut 0.2 m from the left bearing: left 0.2 m + bearing, right 0.6 m + bearing,
    # the sides in parallel, then the nut
    left = 1 / (0.2 / EA + 1 / kb)
    right = 1 / (0.6 / EA + 1 / kb)
    want = 1 / (1 / (left + right) + 1 / kn)
    assert Screw(**BOTH).axial_n_per_m(-0.2) == pytest.approx(want, rel=1e-12)
    assert want == pytest.approx(4.2170e8, rel=1e-4)   # by hand: 1/(1/(4.8805e8 + 2.4115e8) + 1e-9)
    # rigid bearings and nut: K tends to the shaft alone
    rigid = Screw(**dict(BOTH, bearing_n_per_m=1e15, nut_n_per_m=1e15))
    assert rigid.axial_n_per_m(0.0) == pytest.approx(4 * EA / 0.8, rel=1e-5)


def test_the_loader_derives_k_at_and_k_and_the_model_uses_them():
    y = with_screw(ONE).axes["Y"]
    s, p = y.plant.screw, y.plant
    assert len(p.k_at) == SUPPORT_POINTS and p.k_at[0][0] == y.travel_mm[0] and p.k_at[-1][0] == y.travel_mm[1]
    assert p.k == pytest.approx(s.axial_n_per_m(0.0), rel=1e-12)      # mid-travel of [-300, 300]
    for x_mm, _ in p.k_at[::8]:                         # at the support points: exactly the geometry's
        assert y.at(x_mm * 1e-3).plant.k == pytest.approx(s.axial_n_per_m(x_mm * 1e-3), rel=1e-12)
    for x_m in np.linspace(-0.3, 0.3, 41):              # between them: within the interpolation error
        assert p.k_at_m(x_m) == pytest.approx(s.axial_n_per_m(x_m), rel=2e-4)
    # the nut moves away from the fixed end (-400 mm): K falls across the travel
    assert p.k_at_m(-0.3) / p.k_at_m(0.3) == pytest.approx(s.axial_n_per_m(-0.3) / s.axial_n_per_m(0.3))
    assert p.k_at_m(-0.3) > 2 * p.k_at_m(0.3)


def test_a_dump_validates_again_and_k_given_that_agrees_is_accepted():
    m = with_screw(ONE)
    assert "k_at" not in m.model_dump()["axes"]["Y"]["plant"]      # one source: the screw
    assert machine.parse(m.model_dump(), "<test>") == m
    k = Screw(**ONE).axial_n_per_m(0.0)
    assert with_screw(ONE, k=k * (1 + 5e-4)).axes["Y"].plant.k == pytest.approx(k, rel=1e-12)


def test_schedule_points_of_a_screw_are_the_ends_quarters_and_middle():
    assert support_points_mm(with_screw(ONE).axes["Y"]) == [-300.0, -150.0, 0.0, 150.0, 300.0]


@pytest.mark.parametrize("screw,plant,msg", [
    (ONE, {"k": 1e8}, r"plant.k \(1e\+08 N/m\) differs from plant.screw's K at mid-travel \(2.44"),
    (ONE, {"k": 1e8, "k_at": [[-300.0, 1e8], [300.0, 1e8]]}, "k_at and plant.screw both given"),
    (dict(ONE, fixed_at_mm=0.0), {}, "inside travel_mm"),
    (dict(BOTH, length_mm=500.0), {}, "not between the fixed bearings at -400 and 100 mm"),
    (dict(ONE, fixed="both"), {}, "needs length_mm"),
    (dict(ONE, length_mm=800.0), {}, 'for fixed = "both" only'),
    (dict(ONE, fixed="neither"), {}, "axes.Y.plant.screw.fixed"),
    (dict(ONE, diameter_mm=-34.0), {}, "axes.Y.plant.screw.diameter_mm"),
    (dict(ONE, bearing_n_per_m=1e9), {}, None),                      # the valid case, for contrast
])
def test_bad_screws_are_one_line_errors(screw, plant, msg):
    if msg is None:
        with_screw(screw, **plant)
        return
    with pytest.raises(ConfigError, match=msg) as ei:
        with_screw(screw, **plant)
    assert "\n" not in ei.value.oneline()


def test_a_screw_needs_a_linear_axis_with_a_travel():
    data = MCU5X.model_dump()
    data["axes"]["A"]["plant"]["screw"] = ONE
    with pytest.raises(ConfigError, match="rotary axis takes no plant.screw"):
        machine.parse(data, "<test>")
    data = MCU5X.model_dump()
    data["axes"]["Y"]["plant"]["screw"] = ONE
    del data["axes"]["Y"]["travel_mm"]
    with pytest.raises(ConfigError, match="plant.screw needs travel_mm"):
        machine.parse(data, "<test>")


def test_the_docs_example_loads_with_the_numbers_it_states():
    import tomllib
    from pathlib import Path
    text = (Path(__file__).resolve().parents[2] / "docs" / "machine.md").read_text()
    start = text.index("    [axes.Y.plant]\n    jm = 0.1777\n    bm = 6.51\n    mt = 625.8")
    block = text[start:text.index("\n\n", start)]
    plant = tomllib.loads("\n".join(line[4:] for line in block.splitlines()))["axes"]["Y"]["plant"]
    data = MCU5X.model_dump()
    data["axes"]["Y"]["plant"] = plant
    p = machine.parse(data, "<docs>").axes["Y"].plant
    assert [round(k, -6) for k in (p.k_at_m(-0.3), p.k, p.k_at_m(0.3))] == [3.96e8, 2.44e8, 1.76e8]

"""The schedule of settings along the travel (shared/schedule.py): validation, interpolation, the
machine file's [[axes.X.schedule]]."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from machdr.shared import machine
from machdr.shared.errors import ConfigError
from machdr.shared.gains import Gains, Notch
from machdr.shared.schedule import GainSchedule, settings_of

from tests.simulator.simhelp import MCU5X, with_axis

G1, G2 = Gains(kpp=30.0, kvp=8.0, kvi=600.0), Gains(kpp=40.0, kvp=12.0, kvi=900.0, vel_ff=0.5)


def sched(*pts):
    return GainSchedule(points=[{"position_mm": x, "gains": g} for x, g in pts])


def test_linear_between_points_constant_beyond():
    s = sched((-100.0, G1), (100.0, G2))
    mid = s.at(0.0)
    assert (mid.kpp, mid.kvp, mid.kvi, mid.vel_ff) == pytest.approx((35.0, 10.0, 750.0, 0.25))
    assert s.at(-0.5).same(G1) and s.at(0.5).same(G2) and s.at(0.1).same(G2)
    assert settings_of(s.as_dict()).same(s) and settings_of(G1.as_dict()).same(G1)


@pytest.mark.parametrize("pts,needle", [
    (((100.0, G1), (-100.0, G2)), "positions must increase"),
    (((0.0, G1),), "at least 2"),
    (((0.0, G1), (0.0, G2)), "positions must increase"),
    (((0.0, G1), (10.0, G2.update(filters=(Notch(freq_hz=60, bandwidth_hz=20, depth_db=-10),)))),
     "one filter set"),
])
def test_invalid_schedules_are_refused(pts, needle):
    with pytest.raises(ValidationError, match=needle):
        sched(*pts)


def test_machine_file_schedule_inside_the_travel_of_a_linear_axis():
    lo, hi = MCU5X.axes["Y"].travel_mm
    pts = [{"position_mm": lo, "gains": G1.as_dict()}, {"position_mm": hi, "gains": G2.as_dict()}]
    m = with_axis(MCU5X, "Y", schedule=pts)
    assert m.axes["Y"].schedule.at(0.0).kpp == pytest.approx(35.0)
    with pytest.raises(ConfigError, match="outside the travel"):
        with_axis(MCU5X, "Y", schedule=[pts[0], {**pts[1], "position_mm": hi + 1}])
    with pytest.raises(ConfigError, match="needs a linear axis"):
        with_axis(MCU5X, "A", schedule=[{"position_mm": 0, "gains": G1.as_dict()},
                                        {"position_mm": 1, "gains": G1.as_dict()}])


def test_toml_form():
    text = machine._read("mcu5x")[0] + (
        '\n[[axes.Y.schedule]]\nposition_mm = -300.0\ngains = { kpp = 30.0, kvp = 8.0, kvi = 600.0 }\n'
        '\n[[axes.Y.schedule]]\nposition_mm = 300.0\ngains = { kpp = 40.0, kvp = 12.0, kvi = 900.0 }\n')
    from machdr.shared.tomlconfig import loads
    m = machine.parse(loads(text, "<t>"), "<t>")
    assert m.axes["Y"].schedule.positions_mm == [-300.0, 300.0]


def test_drive_at_and_drive_from_carry_a_model_and_back():
    from machdr.shared.model import Drive
    from machdr.shared.schedule import drive_at, drive_from
    y = MCU5X.axes["Y"]
    lo, hi = y.travel_mm
    ax = with_axis(MCU5X, "Y", plant={**y.plant.model_dump(), "k_at": [[lo, 0.7 * y.plant.k],
                   [0.5 * (lo + hi), y.plant.k], [hi, 1.3 * y.plant.k]]}).axes["Y"]
    mid = Drive.from_axis(ax)
    there = drive_at(mid, ax, hi * 1e-3, 100.0)
    assert float(there.k) == pytest.approx(1.3 * y.plant.k) and float(there.mt) == pytest.approx(y.plant.mt + 100)
    back = drive_from(there, ax, hi * 1e-3, 100.0)
    assert float(back.k) == pytest.approx(y.plant.k) and float(back.mt) == pytest.approx(y.plant.mt)


def test_a_model_without_a_table_mass_takes_a_payload_as_the_file_s_table_would():
    # the rigid-motor limit (Mt unknown): Mt is a token 1e-6 of Je, so adding 250 kg to it would
    # drop the table mode 60-fold; the payload lowers K/Mt by Mt/(Mt + p) with the file's Mt and
    # adds its inertia p R^2 to the motor
    from machdr.shared.model import Drive
    from machdr.shared.schedule import drive_at, drive_from
    y = MCU5X.axes["Y"]
    full = Drive.from_axis(y)
    r2 = float(full.r) ** 2
    je = float(full.jm) + y.plant.mt * r2
    limit = full.replace(jm=je * (1 - 1e-6), mt=1e-6 * je / r2)
    loaded = drive_at(limit, y, None, 250.0)
    ratio = (float(loaded.k) / float(loaded.mt)) / (float(limit.k) / float(limit.mt))
    assert ratio == pytest.approx(y.plant.mt / (y.plant.mt + 250.0))
    assert float(loaded.jm) == pytest.approx(float(limit.jm) + 250.0 * r2)
    back = drive_from(loaded, y, None, 250.0)
    assert float(back.mt) == pytest.approx(float(limit.mt)) and float(back.jm) == pytest.approx(float(limit.jm))
    # a model with its table mass just adds the payload
    assert float(drive_at(full, y, None, 250.0).mt) == pytest.approx(y.plant.mt + 250.0)


def test_support_points_keep_the_extremes_of_k_and_at_most_max_points():
    from machdr.shared.schedule import MAX_POINTS, extreme_points_mm, support_points_mm
    y = MCU5X.axes["Y"]
    k = y.plant.k
    dip = with_axis(MCU5X, "Y", plant={**y.plant.model_dump(), "k_at": [
        [-300, k], [-150, 0.5 * k], [0, k], [300, k]]}).axes["Y"]
    assert extreme_points_mm(dip) == [-300, -150, 0, 300]      # the softest place is not the middle
    xs = [-300 + 30 * i for i in range(21)]                      # 19 points inside the travel
    dense = with_axis(MCU5X, "Y", plant={**y.plant.model_dump(), "k_at": [
        [x, k * (1 + 0.3 * x / 300) if x != 60 else 0.6 * k] for x in xs]}).axes["Y"]
    pts = support_points_mm(dense)
    assert len(pts) == MAX_POINTS and {-300, 0, 60, 300} <= set(pts) and pts == sorted(pts)

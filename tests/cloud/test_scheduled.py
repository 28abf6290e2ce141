"""Scheduled settings (issue 18): each support point designed on the plant there, robust over the
payload range, at the group's bandwidth; off (and without k_at) the design is the plain one."""

from __future__ import annotations

import pytest

from machdr.cloud import engine, robust, tune
from machdr.cloud.design import recommendation
from machdr.shared.model import Drive

from tests.simulator.simhelp import MCU5X, with_axis

Y = MCU5X.axes["Y"]
LO, HI = Y.travel_mm
VARIED = with_axis(MCU5X, "Y", plant={**Y.plant.model_dump(), "mt_payload_kg": (0.0, 250.0),
                                       "k_at": [[LO, 0.7 * Y.plant.k], [0.0, Y.plant.k], [HI, 1.3 * Y.plant.k]]})
ONLY_Y = VARIED.model_copy(update={"axes": {"Y": VARIED.axes["Y"]},
                                   "machine": VARIED.machine.model_copy(update={"sync_groups": []})})


@pytest.fixture(scope="module")
def design():
    return engine.tune_machine(ONLY_Y, verify=False, circle=False, structure="p-pi", schedule=True)


def test_every_point_and_between_holds_on_the_true_plant(design):
    a = design.axes[0]
    lim = tune.Constraints.from_tuning(ONLY_Y.tuning_for("Y"))
    ax = ONLY_Y.axes["Y"]
    assert a.schedule.positions_mm == [LO, 0.0, HI] and not a.infeasible
    for x_mm in (LO, 0.5 * LO, 0.0, 0.5 * HI, HI):          # the points and halfway between
        g = a.schedule.at(x_mm * 1e-3)
        for m in (0.0, 125.0, 250.0):                        # the payload range, its middle too
            true = ax.at(x_mm * 1e-3, m)
            c = robust.Case("true", Drive.from_axis(true))
            miss = robust.deficits(robust.worst([c], g), lim)
            assert all(v <= 0.01 for v in miss.values()), (x_mm, m, miss)
    # each point at the group's bandwidth (the axis alone: its own robust one)
    for p in a.schedule_points:
        assert p["bw_hz"] == pytest.approx(design.groups[0].bw_hz, rel=2e-3)
        assert p["best_bw_hz"] >= 0.99 * p["bw_hz"]
    # the stiff end could go faster alone: the schedule's gains differ along the travel
    assert a.schedule_points[-1]["best_bw_hz"] > 1.15 * a.schedule_points[0]["best_bw_hz"]
    assert a.schedule.points[0].gains.kpp != a.schedule.points[-1].gains.kpp


def test_off_or_without_k_at_the_design_is_the_plain_one():
    plain = engine.tune_machine(MCU5X, verify=False, circle=False, structure="p-pi")
    on = engine.tune_machine(MCU5X, verify=False, circle=False, structure="p-pi", schedule=True)
    assert on.model_dump_json() == plain.model_dump_json()
    assert "schedule" not in plain.model_dump_json()
    off = engine.tune_machine(ONLY_Y, verify=False, circle=False, structure="p-pi")
    assert off.axes[0].schedule is None and "schedule" not in off.model_dump_json()
    assert b"schedule" not in recommendation(off, seq=1, reason="t").to_bytes()

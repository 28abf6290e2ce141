"""A scheduled recommendation on the agent: each point checked like one design, written, read back,
logged and rolled back as a whole through the driver's owner (as the daemon runs it); refused by
LinuxCNC where its HAL has no machdr_sched for the axis."""

from __future__ import annotations

import asyncio

import pytest

from machdr.agent import apply as ap
from machdr.agent.audit import AuditLog
from machdr.agent.config import LinuxcncSection
from machdr.agent.halsettings import AxisNames
from machdr.agent.linuxcnc import LinuxCNCDriver
from machdr.agent.owner import DriverOwner
from machdr.agent.policy import Policy, check
from machdr.cloud import design as cd
from machdr.cloud import engine
from machdr.shared.schedule import settings_of
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.cloud.test_scheduled import HI, LO, ONLY_Y, VARIED
from tests.simulator.simhelp import MCU5X

Y = MCU5X.axes["Y"]


def scheduled_rec():
    d = engine.tune_machine(ONLY_Y, verify=False, circle=False, structure="p-pi", schedule=True)
    rec = cd.recommendation(d, seq=1, reason="test")
    return rec.model_copy(update={"machine_id": "mcu5x"})


def test_check_apply_and_roll_back_a_schedule(tmp_path):
    rec = scheduled_rec()
    sched = rec.axes[0].schedule
    assert sched is not None and sched.positions_mm == [LO, 0.0, HI]
    owner = DriverOwner(VARIED.axes, lambda: SimulatedTNC640(VARIED, realism=False))
    audit = AuditLog(tmp_path / "audit.jsonl", "mcu5x")

    async def go():
        await owner.start()
        drv = owner.driver
        current = await owner.call(owner.gains)
        assert check(VARIED, rec, current, Policy(max_step_ratio=5.0), drv) == {}
        # a point with too big a step is refused, and says which point
        far = sched.points[2].model_copy(update={"gains": sched.points[2].gains.update(kpp=9 * Y.gains.kpp)})
        bad = sched.model_copy(update={"points": [*sched.points[:2], far]})
        ax = rec.axes[0].model_copy(update={"schedule": bad})
        out = check(VARIED, rec.model_copy(update={"axes": [ax]}), current, Policy(max_step_ratio=5.0), drv)
        assert any(f"schedule point {HI:g} mm" in r for r in out["Y"]), out
        res = await owner.call(ap.apply, drv, audit, {"Y": sched}, rec_id=rec.rec_id, reason="t")
        assert res.applied and (await owner.call(drv.read_schedule, "Y")).same(sched)
        entry = [e for e in audit.entries() if e.action == "applied"][-1]
        assert settings_of(entry.after).same(sched) and settings_of(entry.before).same(Y.gains)
        back = await owner.call(ap.apply, drv, audit, {"Y": settings_of(entry.before)}, rec_id=None,
                                reason="rollback", action="rolled_back")
        assert back.applied and await owner.call(drv.read_schedule, "Y") is None
        assert (await owner.call(drv.read_gains, "Y")).same(Y.gains)
        await owner.close() if hasattr(owner, "close") else None
    asyncio.run(go())


def test_linuxcnc_without_its_scheduler_refuses_a_schedule_in_one_line():
    """A HAL without machdr_sched wired for the axis (found when the driver opened; the rule
    itself needs no HAL session); tests/agent/linuxcnc/test_driver.py runs one with it."""
    drv = LinuxCNCDriver.__new__(LinuxCNCDriver)
    drv._closed, drv.machine = False, VARIED
    drv._names = {"Y": AxisNames.of(VARIED, "Y", LinuxcncSection())}
    drv._sched = {"Y": None}
    rec = scheduled_rec()
    why = LinuxCNCDriver.setting_reasons(drv, "Y", rec.axes[0].after, schedule=rec.axes[0].schedule)
    assert why == ["axis Y: no machdr_sched component drives its pid gains in this HAL (LinuxCNC's "
                   "pids run one set); wire sched-y as in docs/linuxcnc.md (Scheduled settings), "
                   "or tune without --schedule"]


def test_each_point_s_step_is_taken_from_the_running_schedule_at_that_point():
    """An axis that runs a schedule: a new point's step is from the running schedule's settings at
    that point, not from the one set the axis holds where it stands."""
    rec = scheduled_rec()
    ax = rec.axes[0]
    p = ax.schedule.points
    up = lambda g, k: g.update(**{n: getattr(g, n) * k for n in ("kpp", "kvp", "kvi")})  # noqa: E731
    new = ax.schedule.model_copy(update={"points": [p[0], p[1], p[2].model_copy(
        update={"gains": up(p[2].gains, 1.3)})]})
    running = ax.schedule.model_copy(update={"points": [p[0], p[1], p[2].model_copy(
        update={"gains": up(p[2].gains, 1.3 / 1.2)})]})
    here = p[1].gains                                  # the axis stands at mid-travel
    ax = ax.model_copy(update={"before": here, "schedule": new})
    rec = rec.model_copy(update={"axes": [ax]})
    policy = Policy(max_step_ratio=1.25, margin_slack_db=100.0, check_peaks=False)
    alone = check(VARIED, rec, {"Y": here}, policy)
    assert alone and all(f"schedule point {HI:g} mm" in r for r in alone["Y"]), alone
    assert check(VARIED, rec, {"Y": here}, policy, running={"Y": running}) == {}


def test_a_model_identified_off_mid_travel_is_carried_from_where_it_was_taken():
    """The recommendation's model records where it was identified (a plan's last capture is at
    its stiff end): the agent's per-point margins and its verification carry it from there."""
    from machdr.agent.policy import _schedule
    from machdr.agent.verify import plant_at
    from machdr.shared.axismodel import AxisModel
    from machdr.shared.schedule import drive_at
    rec = scheduled_rec()
    ax = VARIED.axes["Y"]
    stiff = drive_at(rec.axes[0].model.drive(), ax, HI * 1e-3)
    there = AxisModel.from_drive("Y", stiff, position=HI * 1e-3)
    moved = rec.axes[0].model_copy(update={"model": there})
    soft = plant_at(VARIED, moved, LO * 1e-3)
    assert float(soft.k) == pytest.approx(ax.plant.k_at_m(LO * 1e-3)) and float(soft.k) < 0.6 * float(stiff.k)
    assert float(plant_at(VARIED, moved, HI * 1e-3).k) == pytest.approx(float(stiff.k))
    # the same without a schedule: the verification runs where the axis stands, not where the
    # model was identified
    plain = moved.model_copy(update={"schedule": None})
    assert float(plant_at(VARIED, plain, 0.0).k) == pytest.approx(ax.plant.k_at_m(0.0))
    # the same verdict (none) as on the mid-travel model; the model taken as mid-travel would
    # see the soft end 1.3 x too stiff
    assert _schedule(VARIED, moved, Y.gains, Policy(max_step_ratio=5.0)) == []
    assert "position" in there.model_dump() and "position" not in rec.axes[0].model.model_dump()

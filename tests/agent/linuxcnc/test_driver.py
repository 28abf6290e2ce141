"""The LinuxCNC driver on a real halrun session of the mcu5x rig: settings in HAL with read-back
through halcmd, apply and rollback, an excitation, the abort of a following-error trip, and
settings scheduled along the travel through machdr_sched."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from machdr.agent import apply as applying
from machdr.agent.audit import AuditLog
from machdr.agent.config import AgentConfig
from machdr.agent.capture import plan_capture, run
from machdr.agent.drivers import open_driver
from machdr.shared import machine
from machdr.shared.errors import DriverError, GainError
from machdr.shared.gains import Notch
from machdr.shared.schedule import GainSchedule, SchedulePoint

from .rigkit import getp, halcmd, needs_linuxcnc, rig

pytestmark = [pytest.mark.slow, needs_linuxcnc]

MCU = machine.load("mcu5x")
R = MCU.axes["X"].r_m_rad


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    with rig("mcu5x", tmp_path_factory.mktemp("rig")):
        cfg = AgentConfig.model_validate({"agent": {"driver": "linuxcnc"}})
        drv = open_driver("linuxcnc", MCU, cfg)
        yield drv
        drv.close()


@pytest.fixture
def x(driver):
    """Axis X at the machine file's settings before and after the test."""
    driver.write_gains("X", MCU.axes["X"].gains)
    yield driver
    halcmd("setp", "gate-x.ferror", "0.005")
    driver.write_gains("X", MCU.axes["X"].gains)
    _at_rest(driver)


def _at_rest(driver, timeout_s: float = 3.0) -> None:
    """Wait until axis X is still, so that no test starts on the last one's motion."""
    deadline = time.monotonic() + timeout_s
    while abs(driver.read_state("X").speed_rad_s) > 0.05:
        assert time.monotonic() < deadline, f"axis X still moving: {driver.read_state('X')}"
        time.sleep(0.05)


def test_settings_read_from_hal_are_the_machine_files(x):
    for a in MCU.axes:
        assert x.read_gains(a).same(MCU.axes[a].gains), a


def test_written_settings_are_the_hal_pins(x):
    new = MCU.axes["X"].gains.update(kpp=55.5, kvp=12.25, kvi=1234.5, vel_ff=0.8)
    x.write_gains("X", new)
    assert getp("pid-x-vel.Pgain") == 12.25 and getp("pid-x-vel.Igain") == 1234.5
    assert getp("pid-x-pos.Pgain") == pytest.approx(55.5 / R, rel=5e-7)
    assert getp("pid-x-pos.FF1") == pytest.approx(0.8 / R, rel=5e-7)
    assert x.read_gains("X").same(new)


def test_a_notch_is_a_biquad_whose_design_reads_back(x):
    notch = Notch(freq_hz=152.0, bandwidth_hz=30.0, depth_db=-20.0)
    x.write_gains("X", MCU.axes["X"].gains.update(filters=[notch.model_dump()]))
    assert getp("bq-x-0.enable") == 1.0 and getp("bq-x-1.enable") == 0.0
    assert getp("gate-x.filter-freq-0") == 152.0
    assert x.read_gains("X").filters == (notch,)
    # changed by hand, slightly (a large change of n1 moves the filter's DC gain and shakes the
    # axis): no longer the recorded design
    halcmd("setp", "bq-x-0.n1", repr(getp("bq-x-0.n1") * (1 + 1e-4)))
    with pytest.raises(DriverError, match="not the design"):
        x.read_gains("X")


def test_unsafe_or_unsupported_settings_change_nothing(x):
    before = x.read_gains("X")
    with pytest.raises(GainError, match="kvp"):
        x.write_gains("X", before.update(kvp=1e6))
    with pytest.raises(GainError, match="acc_ff"):
        x.write_gains("X", before.update(acc_ff=1e-4))
    assert x.read_gains("X").same(before) and getp("pid-x-vel.Pgain") == 10.0


def test_the_agent_refuses_what_linuxcnc_cannot_run_before_writing(x):
    """The policy check asks the driver (no HAL access): a recommendation with an acceleration
    feedforward is refused with the machine-file fix, a vel_ff-only one passes."""
    import datetime as dt

    from machdr.agent.policy import Policy, check
    from machdr.shared.recommendation import AxisModel, AxisRecommendation, Recommendation
    before = x.read_gains("X")

    def rec(after):
        return Recommendation(rec_id="r1", machine_id="mcu5x", seq=1,
                              created_utc=dt.datetime.now(dt.timezone.utc).isoformat(),
                              axes=[AxisRecommendation(axis="X", before=before, after=after,
                                                       model=AxisModel.from_axis("X", MCU.axes["X"]),
                                                       predicted={})])
    bad = check(MCU, rec(before.update(acc_ff=1e-4)), {"X": before}, Policy(), x)
    assert "acc_ff cannot be set on LinuxCNC" in bad["X"][0]
    assert check(MCU, rec(before.update(vel_ff=0.8)), {"X": before}, Policy(), x) == {}
    assert x.read_gains("X").same(before)


def test_apply_then_rollback_restores_the_hal_values(x, tmp_path):
    audit = AuditLog(tmp_path / "audit.db", "mcu5x")
    before = x.read_gains("X")
    target = before.update(kvp=13.0, kvi=1100.0, kpp=50.0)
    res = applying.apply(x, audit, {"X": target}, rec_id="r1", reason="test")
    assert res.applied, res.reason
    assert getp("pid-x-vel.Pgain") == 13.0 and getp("pid-x-vel.Igain") == 1100.0
    applying.restore(x, audit, {"X": before}, rec_id="r1", reason="rollback")
    assert getp("pid-x-vel.Pgain") == 10.0 and getp("pid-x-vel.Igain") == 1000.0
    assert x.read_gains("X").same(before)
    audit.close()


def test_an_excitation_is_recorded_without_a_missed_sample(x):
    over = getp("sampler.0.overruns")
    cmd = 3.0 * np.sin(2 * np.pi * 20 * np.arange(8000) / 1e4)
    start = x.read_state("X").position
    rec = x.excite("X", "velocity", cmd, block=1000)
    assert len(rec) == 8000 and not rec.aborted
    assert getp("sampler.0.overruns") == over
    np.testing.assert_array_equal(rec.command, cmd)
    assert abs(rec.position[0] - start) < 1e-6
    # the rig's plant and LinuxCNC's pid run the simulated control's axis, sample for sample (0.6 %
    # apart here; the friction, evaluated per substep in the rig, is most of it at lower speeds)
    from machdr.simulator.tnc640 import SimulatedTNC640
    sim = SimulatedTNC640(MCU, realism=True, seed=1).excite("X", "velocity", cmd)
    for name in ("speed_rad_s", "current_a"):
        a, b = getattr(rec, name), getattr(sim, name)
        assert np.sqrt(np.mean((a - b) ** 2)) < 0.02 * np.sqrt(np.mean(b ** 2)), name
    assert x.read_state("X").state == "idle"


def test_a_following_error_trip_aborts_rests_and_restores(x, tmp_path):
    """The gate trips on its ferror within a servo period; the capture is marked aborted, the axis
    rests (held, no speed) and the gains are as before; the next excitation runs."""
    halcmd("setp", "gate-x.ferror", "2e-6")
    cfg = AgentConfig()
    plan = plan_capture(MCU, "X", ["position"], cfg, x.read_gains("X"), x.read_state("X").position,
                        duration_s=3.0)
    res = run(x, plan, tmp_path)
    assert res.aborted and "following error" in res.reason, res.reason
    assert res.samples["position"] < 30_000
    st = x.read_state("X")
    assert st.state == "fault" and abs(st.speed_rad_s) < 0.05
    assert getp("gate-x.abort") == 0.0 and getp("streamer.0.curr-depth") == 0
    assert x.read_gains("X").same(MCU.axes["X"].gains)
    halcmd("setp", "gate-x.ferror", "0.005")
    again = x.excite("X", "position", 1e-5 * np.sin(np.arange(2000) / 50))
    assert len(again) == 2000 and not again.aborted and x.read_state("X").state == "idle"


def test_a_check_that_aborts_stops_the_excitation(x):
    calls = []

    def check(block):
        calls.append(len(block))
        return "stop here" if len(calls) == 2 else None

    rec = x.excite("X", "velocity", 0.3 * np.sin(np.arange(20_000) / 30), check=check, block=1000)
    assert rec.aborted and rec.reason == "stop here" and len(rec) == 2000
    assert getp("gate-x.abort") == 0.0
    assert abs(x.read_state("X").speed_rad_s) < 0.05


def test_a_disabled_axis_is_not_excited(x):
    halcmd("setp", "gate-x.enabled", "0")
    try:
        with pytest.raises(DriverError, match="not enabled"):
            x.excite("X", "position", np.zeros(100))
    finally:
        halcmd("setp", "gate-x.enabled", "1")


def test_a_notch_in_hal_filters_as_the_simulated_controls(x):
    """LinuxCNC's biquad with the driver's coefficients is the simulated control's filter: a
    -30 dB notch at the excitation's 300 Hz cuts the current about 30-fold in both, to within 5 %
    of each other."""
    from machdr.simulator.tnc640 import SimulatedTNC640
    g = MCU.axes["X"].gains.update(filters=[{"type": "notch", "freq_hz": 300.0, "bandwidth_hz": 150.0,
                                             "depth_db": -30.0}])
    t = np.arange(6000) / 1e4
    cmd = 3.0 * np.sin(2 * np.pi * 300 * t) * np.minimum(t / 0.05, 1)
    x.write_gains("X", g)
    rec = x.excite("X", "velocity", cmd)
    sim = SimulatedTNC640(MCU, realism=True, seed=1)
    sim.write_gains("X", g)
    with_notch = sim.excite("X", "velocity", cmd)
    plain = SimulatedTNC640(MCU, realism=True, seed=1).excite("X", "velocity", cmd)
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    assert rms(with_notch.current_a) < 0.05 * rms(plain.current_a)
    assert rms(rec.current_a) == pytest.approx(rms(with_notch.current_a), rel=0.05)
    assert rms(rec.current_a - with_notch.current_a) < 0.01 * rms(plain.current_a)


# --- scheduled settings (machdr_sched, docs/linuxcnc.md "Scheduled settings") ------------------

def _schedule(vel_ff: float = 0.0) -> GainSchedule:
    g = MCU.axes["X"].gains
    return GainSchedule(points=[
        SchedulePoint(position_mm=-300.0, gains=g.update(kpp=40.0, kvp=9.0, kvi=900.0)),
        SchedulePoint(position_mm=0.0, gains=g.update(kpp=48.0, kvp=10.0, kvi=1000.0)),
        SchedulePoint(position_mm=300.0, gains=g.update(kpp=56.0, kvp=11.5, kvi=1150.0, vel_ff=vel_ff))])


def _move(drv, to_m: float, duration_s: float = 1.5) -> None:
    """A smooth (cosine) move of X to ``to_m`` through the position loop; the axis holds there."""
    here = drv.read_state("X").position
    s = 0.5 - 0.5 * np.cos(np.pi * np.arange(int(duration_s * 1e4)) / (duration_s * 1e4 - 1))
    rec = drv.excite("X", "position", (to_m - here) * s)
    assert not rec.aborted, rec.reason
    _at_rest(drv)


def test_a_schedule_reads_back_and_write_gains_switches_it_off(x):
    sched = _schedule(vel_ff=0.5)
    x.write_schedule("X", sched)
    assert x.read_schedule("X").same(sched) and getp("sched-x.running") == 1.0
    assert x.read_schedule("Y") is None and x.read_schedule("A") is None   # one set; rotary: none
    x.write_gains("X", MCU.axes["X"].gains)
    assert x.read_schedule("X") is None and getp("sched-x.running") == 0.0
    assert x.read_gains("X").same(MCU.axes["X"].gains) and getp("pid-x-vel.Pgain") == 10.0
    with pytest.raises(GainError, match="schedule point 300 mm"):     # each point checked
        x.write_schedule("X", _schedule().model_copy(update={"points": [
            *_schedule().points[:2], SchedulePoint(position_mm=300.0, gains=MCU.axes["X"].gains.update(
                acc_ff=1e-4))]}))
    assert x.read_schedule("X") is None


def test_the_pid_gains_are_the_schedule_at_the_feedback_position(x):
    """At two held positions (and at the one the axis came back to) the pids' gain pins are the
    schedule's linear interpolation at the measured position, to halcmd's 7 digits."""
    sched = _schedule()
    x.write_schedule("X", sched)
    start = x.read_state("X").position
    kpp = {}
    try:
        for to in (0.1, -0.05, start):
            _move(x, to)
            v = x.hal.get(["pid-x-pos.feedback", "pid-x-pos.Pgain", "pid-x-pos.FF1", "pid-x-vel.Pgain",
                           "pid-x-vel.Igain"])
            at = sched.at(v["pid-x-pos.feedback"])
            assert abs(v["pid-x-pos.feedback"] - to) < 1e-4
            assert v["pid-x-pos.Pgain"] == pytest.approx(at.kpp / R, rel=1e-6)
            assert v["pid-x-vel.Pgain"] == pytest.approx(at.kvp, rel=1e-6)
            assert v["pid-x-vel.Igain"] == pytest.approx(at.kvi, rel=1e-6)
            assert v["pid-x-pos.FF1"] == 0.0
            assert x.read_gains("X").same(at, rel=2e-6)
            kpp[to] = x.read_gains("X").kpp
        assert kpp[0.1] == pytest.approx(48.0 + 8.0 / 3, rel=1e-3)      # not the one set's 48
        assert kpp[-0.05] == pytest.approx(48.0 - 8.0 / 6, rel=1e-3)
    finally:
        x.write_gains("X", MCU.axes["X"].gains)


def test_a_scheduled_recommendation_is_checked_applied_and_rolled_back_through_the_owner(x, tmp_path):
    """As the daemon runs it (tests/agent/test_policy_schedule.py on the simulated control): the
    agent's checks per point, apply (HAL read back), the audit entry, rollback to the one set."""
    from machdr.agent.linuxcnc import LinuxCNCDriver
    from machdr.agent.owner import DriverOwner
    from machdr.agent.policy import Policy, check
    from machdr.cloud import design as cd
    from machdr.cloud import engine
    from machdr.shared.schedule import settings_of
    from tests.simulator.simhelp import with_axis
    ax = MCU.axes["X"]
    lo, hi = ax.travel_mm
    varied = with_axis(MCU, "X", plant={**ax.plant.model_dump(), "k_at": [[lo, 0.7 * ax.plant.k],
                                                                          [0.0, ax.plant.k], [hi, 1.3 * ax.plant.k]]})
    only_x = varied.model_copy(update={"axes": {"X": varied.axes["X"]},
                                       "machine": varied.machine.model_copy(update={"sync_groups": []})})
    d = engine.tune_machine(only_x, verify=False, circle=False, structure="p-pi", schedule=True)
    rec = cd.recommendation(d, seq=1, reason="test")
    sched = rec.axes[0].schedule
    assert sched is not None and sched.positions_mm == [lo, 0.0, hi]
    owner = DriverOwner(varied.axes, lambda: LinuxCNCDriver(varied))
    audit = AuditLog(tmp_path / "audit.db", "mcu5x")

    async def go():
        await owner.start()
        drv = owner.driver
        current = await owner.call(owner.gains)
        assert check(varied, rec, current, Policy(max_step_ratio=5.0), drv) == {}
        res = await owner.call(applying.apply, drv, audit, {"X": sched}, rec_id=rec.rec_id, reason="t")
        assert res.applied, res.reason
        assert (await owner.call(drv.read_schedule, "X")).same(sched) and getp("sched-x.running") == 1.0
        entry = [e for e in audit.entries() if e.action == "applied"][-1]
        assert settings_of(entry.after).same(sched) and settings_of(entry.before).same(ax.gains)
        back = await owner.call(applying.apply, drv, audit, {"X": settings_of(entry.before)}, rec_id=None,
                                reason="rollback", action="rolled_back")
        assert back.applied and await owner.call(drv.read_schedule, "X") is None
        assert (await owner.call(drv.read_gains, "X")).same(ax.gains)
        await owner.close()
    try:
        asyncio.run(go())
    finally:
        audit.close()
    assert getp("sched-x.running") == 0.0 and getp("pid-x-vel.Pgain") == 10.0


def test_a_hal_without_the_scheduler_wired_refuses_schedules(x):
    """Y's pid gains unlinked from sched-y (a HAL without the component, as a machine's may be):
    a half wiring is an error at open; unwired, Y runs one set written to its pids and refuses a
    schedule with the fix; X (wired) still takes one."""
    from machdr.agent.linuxcnc import LinuxCNCDriver
    pins = ["pid-y-pos.Pgain", "pid-y-pos.FF1", "pid-y-vel.Pgain", "pid-y-vel.Igain"]
    sigs = ["y-pos-pgain", "y-pos-ff1", "y-vel-pgain", "y-vel-igain"]
    try:
        halcmd("unlinkp", pins[0])
        with pytest.raises(DriverError, match="sched-y drives some pid gains but not pid-y-pos.Pgain"):
            LinuxCNCDriver(MCU)
        for p in pins[1:]:
            halcmd("unlinkp", p)
        drv = LinuxCNCDriver(MCU)
        g = MCU.axes["Y"].gains
        sched = GainSchedule(points=[SchedulePoint(position_mm=-300.0, gains=g),
                                     SchedulePoint(position_mm=300.0, gains=g.update(kpp=36.0))])
        why = drv.setting_reasons("Y", g, schedule=sched)
        assert why == ["axis Y: no machdr_sched component drives its pid gains in this HAL (LinuxCNC's "
                       "pids run one set); wire sched-y as in docs/linuxcnc.md (Scheduled settings), "
                       "or tune without --schedule"]
        with pytest.raises(GainError, match="no machdr_sched"):
            drv.write_schedule("Y", sched)
        drv.write_gains("Y", g.update(kpp=33.0))
        assert getp("pid-y-pos.Pgain") == pytest.approx(33.0 / R, rel=5e-7) and drv.read_schedule("Y") is None
        drv.write_gains("Y", g)
        drv.close()
        assert x.setting_reasons("X", MCU.axes["X"].gains, schedule=_schedule()) == []
    finally:
        for p, s in zip(pins, sigs):
            halcmd("net", s, p)
    assert getp("pid-y-pos.Pgain") == pytest.approx(MCU.axes["Y"].gains.kpp / R, rel=5e-7)

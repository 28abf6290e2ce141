"""The LinuxCNC driver on a real halrun session of the mcu5x rig: settings in HAL with read-back
through halcmd, apply and rollback, an excitation, and the abort of a following-error trip."""

from __future__ import annotations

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

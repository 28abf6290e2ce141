"""The agent's own check of a recommendation, and all-or-nothing apply with read-back."""

import datetime as dt

import pytest

from machdr.agent import apply as ap
from machdr.agent.audit import AuditLog
from machdr.agent.policy import Policy, bounds, check
from machdr.shared import machine
from machdr.shared.errors import DriverError
from machdr.shared.gains import Gains
from machdr.shared.recommendation import AxisModel, AxisRecommendation, LoopPrediction, Recommendation
from machdr.simulator.tnc640 import SimulatedTNC640

MCU = machine.load("mcu5x")


def rec_for(targets: dict[str, Gains], machine_id="mcu5x", model_overrides=None, infeasible=()):
    axes = []
    for a, g in targets.items():
        m = AxisModel.from_axis(a, MCU.axes[a])
        if model_overrides:
            m = m.model_copy(update=model_overrides)
        axes.append(AxisRecommendation(axis=a, before=MCU.axes[a].gains, after=g, model=m,
                                       predicted={"velocity": LoopPrediction(), "position": LoopPrediction()},
                                       infeasible=list(infeasible)))
    return Recommendation(rec_id="r1", machine_id=machine_id, seq=1,
                          created_utc=dt.datetime.now(dt.timezone.utc).isoformat(), axes=axes)


def current():
    return {a: ax.gains for a, ax in MCU.axes.items()}


def scaled(axis, f_kpp=1.0, f_kvp=1.0, f_kvi=1.0):
    g = MCU.axes[axis].gains
    return Gains(kpp=g.kpp * f_kpp, kvp=g.kvp * f_kvp, kvi=g.kvi * f_kvi)


def test_a_modest_safe_change_passes():
    assert check(MCU, rec_for({"X": scaled("X", 1.2)}), current(), Policy()) == {}


@pytest.mark.parametrize("target,needle", [
    (lambda: scaled("X", 6.0), "outside the allowed"),             # beyond 5x the file's gain
    (lambda: scaled("X", 2.5), "more than x2"),                      # too big a step
])
def test_unsafe_recommendations_are_refused_with_a_reason(target, needle):
    out = check(MCU, rec_for({"X": target()}), current(), Policy(max_step_ratio=2.0))
    assert "X" in out and any(needle in r for r in out["X"]), out


def test_wrong_machine_and_unstable_model_are_refused():
    assert "*" in check(MCU, rec_for({"X": scaled("X")}, machine_id="other"), current(), Policy())
    # Same gains, but the carried model has a 10x stiffer drive: velocity GM 26.9 -> 6.9 dB.
    stiff = rec_for({"X": scaled("X")}, model_overrides={"kt": 13.6})
    out = check(MCU, stiff, current(), Policy())
    assert any("velocity GM" in r for r in out["X"]), out
    wild = rec_for({"X": scaled("X")}, model_overrides={"kt": 300.0})
    assert any("unstable" in r for r in check(MCU, wild, current(), Policy())["X"])


def test_a_recommendation_computed_from_other_gains_is_stale():
    """The cloud tuned from the file's gains, but the axis has been changed since."""
    now = current()
    now["X"] = scaled("X", 1.1)
    out = check(MCU, rec_for({"X": scaled("X", 1.2)}), now, Policy())
    assert "X" in out and any("other gains than the axis has" in r and "kpp 48 vs 52.8" in r
                              for r in out["X"]), out


def test_bounds_default_to_gain_range_of_the_file():
    lo, hi = bounds(MCU, "Y")["kpp"]
    assert (lo, hi) == pytest.approx((0.2 * 32.0, 5.0 * 32.0))


def test_apply_writes_reads_back_and_logs(tmp_path):
    drv = SimulatedTNC640(MCU, realism=False)
    log = AuditLog(tmp_path / "a.db", "mcu5x")
    targets = {"X": scaled("X", 1.2), "Y": scaled("Y", 1.1)}
    res = ap.apply(drv, log, targets, rec_id="r1", reason="test")
    assert res.applied
    for a, g in targets.items():
        assert drv.read_gains(a).same(g)
    actions = [e.action for e in log.entries()]
    assert actions == ["applying", "applying", "applied", "applied"]
    assert log.entries(action="applied")[0].before == ap.as_dict(MCU.axes["X"].gains)


class FailingOn(SimulatedTNC640):
    """The real simulated control, with the second axis refusing its write."""

    def __init__(self, *a, fail_axis="Y", **kw):
        super().__init__(*a, **kw)
        self.fail_axis = fail_axis

    def write_gains(self, axis, gains):
        if axis == self.fail_axis and not gains.same(MCU.axes[axis].gains):
            raise DriverError(f"{axis}: drive refused the write")
        super().write_gains(axis, gains)


def test_failure_on_one_axis_restores_every_axis(tmp_path):
    drv = FailingOn(MCU, realism=False)
    log = AuditLog(tmp_path / "a.db", "mcu5x")
    res = ap.apply(drv, log, {"X": scaled("X", 1.2), "Y": scaled("Y", 1.1)}, rec_id="r1", reason="t")
    assert not res.applied and "refused" in res.reason
    assert drv.read_gains("X").same(MCU.axes["X"].gains)
    assert drv.read_gains("Y").same(MCU.axes["Y"].gains)
    assert [e.axis for e in log.entries(action="rolled_back")] == ["X", "Y"]
    assert not log.entries(action="applied")

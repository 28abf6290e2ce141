"""Feedforward and current-setpoint filters through the agent's check, apply, read-back, audit
and rollback, on the simulated control."""

import pytest

from machdr.agent import apply as ap
from machdr.agent.audit import AuditLog
from machdr.agent.policy import Policy, check
from machdr.shared.messages import MessageError
from machdr.shared.gains import Gains
from machdr.shared.recommendation import Recommendation
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.agent.test_policy_apply import MCU, current, rec_for
from tests.simulator.simhelp import with_axis

NOTCH = {"type": "notch", "freq_hz": 300.0, "bandwidth_hz": 60.0, "depth_db": -12.0}


def with_ff(axis="X", **kw):
    g = MCU.axes[axis].gains
    je = MCU.axes[axis].plant.jm + MCU.axes[axis].plant.mt * MCU.axes[axis].r_m_rad ** 2
    return g.update(**{"vel_ff": 1.0, "acc_ff": je / MCU.axes[axis].kt, "ff_time_s": 0.001,
                       "filters": [NOTCH], **kw})


def test_feedforward_and_a_notch_are_checked_applied_read_back_logged_and_rolled_back(tmp_path):
    target = with_ff()
    rec = rec_for({"X": target})
    assert check(MCU, rec, current(), Policy()) == {}
    drv = SimulatedTNC640(MCU, realism=False)
    log = AuditLog(tmp_path / "a.db", "mcu5x")
    res = ap.apply(drv, log, {"X": target}, rec_id="r1", reason="test")
    assert res.applied, res.reason
    assert drv.read_gains("X") == target
    entry = [e for e in log.entries() if e.action == "applied"][-1]
    assert entry.after["vel_ff"] == 1.0 and entry.after["filters"] == [NOTCH]
    assert set(entry.before) == {"kpp", "kvp", "kvi"}       # the old shape where all was off
    assert Gains(**entry.after) == target                   # the log says what to restore
    ap.restore(drv, log, {"X": Gains(**entry.before)}, rec_id="r1", reason="rollback")
    assert drv.read_gains("X") == MCU.axes["X"].gains
    back = [e for e in log.entries() if e.action == "rolled_back"][-1]
    assert back.before == target.as_dict() and back.after == MCU.axes["X"].gains.as_dict()


@pytest.mark.parametrize("target,needle", [
    (lambda: with_ff(filters=[{**NOTCH, "freq_hz": 5.0}]), "X.filters[0] (notch).freq_hz = 5 outside"),
    (lambda: with_ff(filters=[{**NOTCH, "depth_db": -60.0}]), "X.filters[0] (notch).depth_db = -60 outside"),
    (lambda: with_ff(acc_ff=1.0), "X.acc_ff = 1 outside"),
    (lambda: with_ff(ff_time_s=0.5), "X.ff_time_s = 0.5 outside"),
])
def test_out_of_bounds_settings_are_refused_with_a_line_naming_them(target, needle):
    out = check(MCU, rec_for({"X": target()}), current(), Policy())
    assert "X" in out and any(r.startswith(needle) and "\n" not in r for r in out["X"]), out


def test_vel_ff_above_its_bound_is_refused():
    tight = with_axis(MCU, "X", bounds={"vel_ff": (0.0, 0.8)})
    out = check(tight, rec_for({"X": with_ff()}), current(), Policy())
    assert any(r.startswith("X.vel_ff = 1 outside the allowed [0, 0.8]") for r in out["X"]), out


def test_vel_ff_above_one_does_not_even_parse_as_a_recommendation():
    doc = rec_for({"X": with_ff()}).model_dump(mode="json")
    doc["axes"][0]["after"]["vel_ff"] = 1.2
    import json
    with pytest.raises(MessageError, match="vel_ff"):
        Recommendation.from_bytes(json.dumps(doc).encode())


def test_a_feedforward_step_limit_is_absolute():
    out = check(MCU, rec_for({"X": with_ff()}), current(), Policy(max_ff_step=0.5))
    assert any(r.startswith("X.vel_ff changes 0 -> 1, more than 0.5") for r in out["X"]), out


def test_a_recommendation_from_other_filters_is_stale():
    now = current()
    now["X"] = MCU.axes["X"].gains.update(filters=[NOTCH])
    out = check(MCU, rec_for({"X": with_ff()}), now, Policy())
    assert any("other gains than the axis has" in r and "filters none vs notch 300/60/-12" in r
               for r in out["X"]), out


def test_a_notch_in_the_loop_is_in_the_margins_check():
    """A lowpass far too low makes X's velocity loop unstable: refused on the margins."""
    bad = MCU.axes["X"].gains.update(filters=[{"type": "lowpass", "freq_hz": 12.0, "damping": 0.2}])
    out = check(MCU, rec_for({"X": bad}), current(), Policy())
    assert any("velocity" in r for r in out["X"]), out

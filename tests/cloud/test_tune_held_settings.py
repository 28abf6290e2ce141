"""The tuner keeps the settings it does not design yet (issue 14's foundation): the axis's
filters are held in the loops it searches, its feedforward is carried into the recommendation,
and with none of them the design is exactly as before."""

import pytest

from machdr.cloud import engine
from machdr.shared import machine
from machdr.shared.gains import Gains

MCU = machine.load("mcu5x")
NOTCH = {"type": "notch", "freq_hz": 300.0, "bandwidth_hz": 60.0, "depth_db": -12.0}


@pytest.fixture(scope="module")
def designs():
    g = MCU.axes["X"].gains.update(vel_ff=1.0, acc_ff=0.01, filters=[NOTCH])
    m = MCU.with_gains({"X": g})
    plain = engine.tune_machine(MCU.model_copy(update={"axes": {"X": MCU.axes["X"]}}), circle=False)
    held = engine.tune_machine(m.model_copy(update={"axes": {"X": m.axes["X"]}}), circle=False)
    return plain.axes[0], held.axes[0]


def test_filters_are_held_in_the_loops_and_feedforward_is_carried(designs):
    plain, held = designs
    assert held.after.vel_ff == 1.0 and held.after.acc_ff == 0.01
    assert [f.model_dump() for f in held.after.filters] == [NOTCH]
    assert held.verified["agree"], held.verified      # python-control, with the notch, agrees
    assert not held.after.same(plain.after.update(vel_ff=1.0, acc_ff=0.01, filters=[NOTCH]))
    assert held.before.filters and held.before.vel_ff == 1.0


def test_without_them_the_design_is_the_three_gain_one(designs):
    plain, _ = designs
    assert set(plain.after.as_dict()) == {"kpp", "kvp", "kvi"}
    assert plain.after == Gains(**plain.after.as_dict())

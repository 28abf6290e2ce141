"""The one settings type: feedforward and current-setpoint filters in Gains, the machine file,
serialisation, same() and the bounds."""

import json
from importlib import resources

import pytest

from machdr.shared import gains as gainset
from machdr.shared import machine
from machdr.shared.errors import ConfigError, GainError
from machdr.shared.gains import Gains, Lowpass, Notch

MCU = machine.load("mcu5x")
TOML = resources.files("machdr.shared.machines").joinpath("mcu5x.toml").read_text()
ISSUE = """
[[axes.Y.filters]]
type = "notch"
freq_hz = 61.0
bandwidth_hz = 20.0
depth_db = -20.0
"""


def _with(extra_gains: str = "", tail: str = ISSUE):
    text = TOML.replace("[axes.Y.gains]\n", "[axes.Y.gains]\n" + extra_gains, 1) + tail
    return machine.parse(machine.loads(text, "m.toml"), "m.toml")


def test_the_issues_machine_file_loads_into_the_axis_gains():
    m = _with("vel_ff = 1.0\nacc_ff = 0.0052\n")
    g = m.axes["Y"].gains
    assert g.vel_ff == 1.0 and g.acc_ff == 0.0052 and g.vis_ff == 0.0 and g.ff_time_s == 0.0
    assert g.filters == (Notch(freq_hz=61.0, bandwidth_hz=20.0, depth_db=-20.0),)
    assert m.axes["X"].gains.feedback_only and not g.feedback_only


@pytest.mark.parametrize("tail,needle", [
    (ISSUE.replace('"notch"', '"bandstop"'), "filters"),
    (ISSUE.replace("-20.0", "3.0"), "depth_db"),
    (ISSUE + "damping = 0.7\n", "damping"),
    (ISSUE * 5, "filters"),
])
def test_a_bad_filter_is_one_line_naming_it(tail, needle):
    with pytest.raises(ConfigError, match=needle) as e:
        _with(tail=tail)
    assert "\n" not in e.value.oneline()


def test_vel_ff_above_one_is_refused_by_the_type():
    with pytest.raises(ConfigError, match="vel_ff"):
        _with("vel_ff = 1.5\n", tail="")


def test_settings_that_are_off_keep_the_old_serialisation():
    g = MCU.axes["Y"].gains
    assert json.loads(g.model_dump_json()) == {"kpp": 32.0, "kvp": 10.0, "kvi": 1000.0}
    assert g.as_dict() == {"kpp": 32.0, "kvp": 10.0, "kvi": 1000.0}
    on = g.update(vel_ff=0.5, filters=[{"type": "lowpass", "freq_hz": 800.0, "damping": 0.7}])
    doc = json.loads(on.model_dump_json())
    assert doc["vel_ff"] == 0.5 and doc["filters"] == [{"type": "lowpass", "freq_hz": 800.0,
                                                          "damping": 0.7}]
    assert Gains.model_validate_json(on.model_dump_json()) == on == Gains(**on.as_dict())
    assert gainset.text(on) == "32/10/1000 vel_ff=0.5 lowpass 800/0.7"


def test_same_compares_every_setting_and_the_filters():
    g = MCU.axes["Y"].gains
    n = Notch(freq_hz=61.0, bandwidth_hz=20.0, depth_db=-20.0)
    a = g.update(vel_ff=1.0, filters=[n])
    assert a.same(a.update(vel_ff=1.0 - 1e-8))
    assert not a.same(a.update(vel_ff=0.9)) and not a.same(g)
    assert not a.same(a.update(filters=[n.model_copy(update={"freq_hz": 62.0})]))
    assert not a.same(a.update(filters=[Lowpass(freq_hz=61.0, damping=0.5)]))
    assert not a.same(a.update(filters=[n, n]))
    assert a.same(a.as_dict()) and g.same({"kpp": 32.0, "kvp": 10.0, "kvi": 1000.0})


def test_bounds_order_is_checked_and_defaults_are_documented():
    with pytest.raises(ConfigError, match="vel_ff bounds"):
        machine.parse({**MCU.model_dump(), "axes": {
            **MCU.model_dump()["axes"], "Y": {**MCU.model_dump()["axes"]["Y"],
                                              "bounds": {"vel_ff": [0.8, 0.2]}}}})
    ax = MCU.axes["Y"]
    b = gainset.ff_bounds(ax)
    je = ax.plant.jm + ax.plant.mt * ax.r_m_rad ** 2
    assert b["vel_ff"] == (0.0, 1.0) and b["ff_time_s"] == (0.0, 0.05)
    assert b["acc_ff"][1] == pytest.approx(2 * je / ax.kt)
    assert b["coulomb_ff"] == (0.0, 0.2 * ax.current_limit_a)
    assert gainset.filter_freq_bounds(ax, 10_000.0) == (10.0, 2250.0)


def test_check_names_the_setting():
    ax = MCU.axes["Y"]
    bad = ax.gains.update(filters=[{"type": "lowpass", "freq_hz": 900.0, "damping": 5.0}])
    with pytest.raises(GainError, match=r"filters\[0\] \(lowpass\).damping = 5 is outside"):
        gainset.check(ax, bad, (0.2, 5.0), 10_000.0)
    assert gainset.check(ax, ax.gains.update(vel_ff=1.0), (0.2, 5.0), 10_000.0).vel_ff == 1.0

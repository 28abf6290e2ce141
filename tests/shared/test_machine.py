"""Machine files: the built-in MCU-5X loads; every invalid value is one line naming the key."""

import tomllib
from importlib import resources

import pytest

from machdr.shared import machine
from machdr.shared.errors import ConfigError


def base() -> str:
    return resources.files("machdr.shared.machines").joinpath("mcu5x.toml").read_text()


def write(tmp_path, text: str):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return p


def test_builtin_by_name_and_by_file_agree(tmp_path):
    a = machine.load("mcu5x")
    b = machine.load(write(tmp_path, base()))
    assert a == b
    assert list(a.axes) == ["X", "Y", "Z", "A", "C"]
    assert a.axes["X"].r_m_rad == pytest.approx(0.01 / (2 * 3.141592653589793))
    assert a.axes["A"].r_m_rad == 1.0
    assert a.groups() == [["X", "Y", "Z", "A", "C"]]


@pytest.mark.parametrize("old,new,key", [
    ("kt = 1.36", "kt = -1.36", "axes.X.kt"),
    ("kt = 1.36", "ktt = 1.36", "axes.X.ktt"),                 # a typo is never ignored
    ('id = "mcu5x"', 'id = "MCU 5X"', "machine.id"),
    ("sample_rate_hz = 10000", "sample_rate_hz = 0", "machine.sample_rate_hz"),
    ("kpp = 48.0", "kpp = nan", "axes.X.gains.kpp"),
    ('kind = "rotary"\nkt = 1500.0', 'kind = "rotary"\nlead_mm = 5.0\nkt = 1500.0', "axes.A"),
    ('sync_groups = [["X", "Y", "Z", "A", "C"]]', 'sync_groups = [["X", "Q"]]', "sync_groups"),
    ("travel_mm = [-300.0, 300.0]", "travel_mm = [300.0, -300.0]", "axes.X"),
    ('kind = "linear"', 'kind = "linaer"', "axes.X.kind"),
])
def test_invalid_value_names_file_and_key(tmp_path, old, new, key):
    text = base().replace(old, new, 1)
    assert text != base()
    with pytest.raises(ConfigError) as ei:
        machine.load(write(tmp_path, text))
    line = ei.value.oneline()
    assert "\n" not in line
    assert key in line and "m.toml" in line


def test_unparsable_and_missing_files(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        machine.load(write(tmp_path, "[machine\nid="))
    with pytest.raises(ConfigError, match="not found"):
        machine.load(tmp_path / "absent.toml")


def test_unknown_axis_lists_the_ones_there_are():
    with pytest.raises(ConfigError) as ei:
        machine.load("mcu5x").axis("W")
    assert "X, Y, Z, A, C" in ei.value.oneline()


def test_other_machine_shapes_are_accepted():
    """A three-axis machine with two groups and an ungrouped axis — not only the MCU-5X."""
    data = tomllib.loads(base())
    data["machine"].update(id="lathe-2", sync_groups=[["X"]])
    data["axes"] = {k: v for k, v in data["axes"].items() if k in ("X", "Z", "C")}
    m = machine.parse(data)
    assert m.groups() == [["X"], ["Z"], ["C"]]
    assert m.tuning_for("X").pos_gm_db == 15.0

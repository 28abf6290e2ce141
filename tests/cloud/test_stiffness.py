"""The screw's stiffness along the travel from captures at several positions (issue 18):
`machdr-cloud stiffness` identifies each, fits K/Mt against position and proposes k_at."""

from __future__ import annotations

import json

import pytest

from machdr.agent.capture import AxisCapture
from machdr.agent.config import AgentConfig
from machdr.cloud import stiffness as stf
from machdr.shared import machine
from machdr.shared.errors import ModelError
from machdr.simulator.tnc640 import SimulatedTNC640

from tests.testkit import cli



def _varied_file(folder):
    from importlib import resources
    text = resources.files("machdr.shared.machines").joinpath("mcu5x.toml").read_text()
    k = 7.0270e7
    line = f"k_at = [[-300.0, {0.7 * k}], [0.0, {k}], [300.0, {1.3 * k}]]\n"
    text = text.replace("[axes.Y.plant]\n", "[axes.Y.plant]\n" + line, 1)
    p = folder / "mcu5x-kx.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("kx")
    path = _varied_file(root)
    m = machine.load(str(path))
    files = []
    for pos_mm in (-240.0, 0.0, 240.0):
        with SimulatedTNC640(m, realism=True, seed=5) as sim:
            res = AxisCapture(m, "Y", ["velocity", "position"], AgentConfig(), duration_s=3.0,
                              position=pos_mm * 1e-3).run(sim, root)
        assert not res.aborted, res.reason
        files.append(str(res.path))
    return path, m, files


def test_the_fit_finds_the_stiffness_along_the_travel(captures):
    path, m, files = captures
    r = cli("machdr-cloud", "stiffness", *files, "--machine", str(path), "--json")
    doc = json.loads(r.stdout)
    p = m.axes["Y"].plant
    assert [round(x["position_mm"]) for x in doc["points"]] == [-240, 0, 240]
    for pt in doc["points"]:   # each capture's K/Mt is that position's
        assert pt["k_mt"] == pytest.approx(p.k_at_m(pt["position_mm"] * 1e-3) / p.mt, rel=0.02)
    assert doc["variation_over_travel"] == pytest.approx(0.6, abs=0.03)      # ±30 %
    for x_mm, k in doc["k_at"]:
        assert k == pytest.approx(p.k_at_m(x_mm * 1e-3), rel=0.03)
    assert doc["k_mt_slope_stderr"] < 0.1 * abs(doc["k_mt_slope_per_mm"])


def test_one_position_is_not_enough():
    pts = [stf.Point(position_mm=0.0, k_mt=1e5, k_mt_stderr=10.0, k=None)] * 2
    with pytest.raises(ModelError, match="at least two"):
        stf.fit("Y", pts)


def test_a_line_through_known_points_is_recovered_with_its_errors():
    pts = [stf.Point(position_mm=x, k_mt=1e5 + 20.0 * x, k_mt_stderr=50.0, k=None)
           for x in (-200.0, -50.0, 100.0, 250.0)]
    f = stf.fit("Y", pts, mt=600.0)
    assert f.k_mt_0 == pytest.approx(1e5) and f.k_mt_slope == pytest.approx(20.0)
    assert 0 < f.k_mt_slope_stderr < 1.0
    assert f.k_at([0.0])[0][1] == pytest.approx(600.0 * 1e5)


def test_a_capture_with_a_payload_is_taken_to_the_empty_table():
    # the table mode of a loaded table is K/(Mt + m); K itself does not change with the payload
    from types import SimpleNamespace

    import pytest

    from machdr.cloud import stiffness as stf
    from machdr.shared.errors import ModelError
    k, mt, m = 7e7, 600.0, 250.0
    loaded = SimpleNamespace(axis="Y", groups={"k_mt": k / (mt + m), "k_mt_stderr": 1.0}, params={"k": k})
    p = stf.point(loaded, 0.2, "c", payload_kg=m, mt=mt)
    assert p.k_mt == pytest.approx(k / mt) and p.k_mt_stderr == pytest.approx((mt + m) / mt)
    with pytest.raises(ModelError, match="table's mass"):
        stf.point(loaded, 0.2, "c", payload_kg=m, mt=None)

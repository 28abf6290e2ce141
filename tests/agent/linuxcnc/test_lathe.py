"""A machine file not tuned for the rig (a 4 kHz, 5 mm-lead lathe; Z's travel away from zero), with
Z's velocity loop in a velocity-mode drive: both axes identified within the targets, Z's Kvp and
Kvi read-only."""

from __future__ import annotations

import pytest

from machdr.agent.capture import AxisCapture
from machdr.agent.config import AgentConfig
from machdr.agent.drivers import open_driver
from machdr.cloud import engine
from machdr.shared import machine
from machdr.shared.errors import GainError

from .rigkit import LATHE, getp, needs_linuxcnc, rig
from .test_capture import TARGETS, errors

pytestmark = [pytest.mark.slow, needs_linuxcnc]


@pytest.fixture(scope="module")
def lathe(tmp_path_factory):
    root = tmp_path_factory.mktemp("lathe")
    path = root / "lathe.toml"
    path.write_text(LATHE)
    m = machine.load(str(path))
    cfg = AgentConfig.model_validate({"agent": {"machine": str(path), "driver": "linuxcnc"},
                                      "linuxcnc": {"axes": {"Z": {"velocity_loop": "drive"}}}})
    with rig(str(path), root / "rig", "--velocity-drive", "Z") as doc:
        assert doc["servo_hz"] == 4000.0 and doc["velocity_drives"] == ["Z"]
        drv = open_driver("linuxcnc", m, cfg)
        start = {a: drv.read_state(a).position for a in m.axes}
        files = {}
        for axis in ("X", "Z"):
            res = AxisCapture(m, axis, ["velocity", "position"], cfg, duration_s=4.0).run(drv, root)
            assert not res.aborted, res.reason
            files[axis] = str(res.path)
        yield {"machine": m, "driver": drv, "files": files, "start": start}
        drv.close()


def test_z_starts_mid_travel_through_the_gates_base(lathe):
    assert getp("gate-z.base") == pytest.approx(-0.205)
    assert lathe["start"] == {"X": pytest.approx(0.0, abs=1e-6), "Z": pytest.approx(-0.205, abs=1e-6)}


@pytest.mark.parametrize("axis", ["X", "Z"])
def test_identified_within_the_targets(lathe, axis):
    m = lathe["machine"]
    (ident,) = engine.identify_files(m, [lathe["files"][axis]])
    err = errors(ident.as_dict(), m.axes[axis])
    print(f"lathe2 {axis} identification error:", {k: f"{100 * v:+.3f} %" for k, v in err.items()},
          "fit error", ident.fit_error)
    for k, tol in TARGETS.items():
        assert abs(err[k]) < tol, (k, err)


def test_a_velocity_mode_drives_gains_are_read_only(lathe):
    drv, m = lathe["driver"], lathe["machine"]
    g = drv.read_gains("Z")
    assert g.same(m.axes["Z"].gains)
    with pytest.raises(GainError, match="the drive's"):
        drv.write_gains("Z", g.update(kvp=1.2))
    drv.write_gains("Z", g.update(kpp=28.0))
    assert getp("pid-z-pos.Pgain") == pytest.approx(28.0 / m.axes["Z"].r_m_rad, rel=5e-7)
    drv.write_gains("Z", g)

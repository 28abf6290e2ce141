"""The HAL rig: its file, its plant's discretisation, and a real halrun session read by halcmd."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from machdr.shared import machine
from machdr.simulator import engine, halrig

from .rigkit import cli, getp, needs_linuxcnc, rig

MCU = machine.load("mcu5x")


def test_hal_file_has_the_cascade_of_every_axis_at_the_servo_rate():
    text = halrig.hal_text(MCU)
    assert "loadrt threads name1=servo-thread period1=100000 fp1=1" in text
    for a in "xyzac":
        for name in (f"pid-{a}-pos", f"pid-{a}-vel", f"gate-{a}", f"plant-{a}", f"bq-{a}-3"):
            assert name in text
    r = MCU.axes["X"].r_m_rad
    assert f"setp sched-x.set-pos-pgain {48.0 / r!r}" in text          # the one set, through
    assert "setp sched-x.set-vel-pgain 10.0" in text and "setp sched-x.set-vel-igain 1000.0" in text
    assert "net x-pos-pgain sched-x.pos-pgain pid-x-pos.Pgain" in text and "sched-a" not in text
    order = [ln.split()[1] for ln in text.splitlines() if ln.startswith("addf") and "-x" in ln]
    at = [order.index(f) for f in ("sched-x", "pid-x-pos.do-pid-calcs", "pid-x-vel.do-pid-calcs", "plant-x")]
    assert at == sorted(at)


@pytest.mark.parametrize("name", ["X", "A"])
def test_substeps_compose_to_the_simulators_exact_discretisation(name):
    """N substeps of h = Ts/N with the command held over Ts give the simulated control's one-step
    map at Ts (both exact zero-order holds of the same continuous plant and dead time)."""
    ax = MCU.axes[name].model_copy(update={"realism": MCU.axes[name].realism.model_copy(
        update={"enabled": False})})
    fs, n = 10_000.0, 5
    p = halrig.plant_params(ax, fs, n, realism=False)
    ns = int(p["nstate"])
    phi = np.array([[p[f"phi-{5 * i + j:02d}"] for j in range(ns)] for i in range(ns)])
    ga, gb = (np.array([p[f"{g}-{i}"] for i in range(ns)]) for g in ("ga", "gb"))
    ref = engine.discretise(ax, 1 / fs)
    # response to a unit current command applied at servo step 0 and held
    d = int(p["delay"])
    u = np.zeros(40 * n + d + 2)
    z, out = np.zeros(ns), []
    for j in range(40 * n):
        u[j + d + 1] = 1.0                       # buffer: u[j] at index j + d + 1
        z = phi @ z + ga * u[j] + gb * u[j + 1]
        if (j + 1) % n == 0:
            out.append(z.copy())
    zr, buf, ref_out = np.zeros(ns), np.zeros(ref.delay_samples + 2), []
    for _ in range(40):
        buf = np.roll(buf, -1)
        buf[-1] = 1.0
        zr = ref.phi @ zr + ref.gamma_a * buf[0] + ref.gamma_b * buf[1]
        ref_out.append(zr.copy())
    np.testing.assert_allclose(np.array(out), np.array(ref_out), rtol=1e-9, atol=1e-12)


def test_fewer_than_five_substeps_are_refused():
    with pytest.raises(Exception, match="at least 5x"):
        halrig.plant_params(MCU.axes["X"], 10_000.0, 4)


@pytest.mark.slow
@needs_linuxcnc
def test_rig_starts_runs_and_stops(tmp_path):
    with rig("mcu5x", tmp_path / "rig") as doc:
        assert doc["servo_hz"] == 10_000.0 and doc["axes"] == ["X", "Y", "Z", "A", "C"]
        assert doc["plant_hz"] >= 5 * doc["servo_hz"]
        assert doc["hal"].endswith("rig.hal")
        r = MCU.axes["X"].r_m_rad
        assert getp("pid-x-vel.Pgain") == 10.0
        assert getp("pid-x-pos.Pgain") == pytest.approx(48.0 / r, rel=1e-6)
        a = getp("plant-x.periods")
        b = getp("plant-x.periods")
        assert b > a > 0                     # the servo thread runs
        again = cli("simulator", "hal-rig", "--machine", "mcu5x", "--dir", str(tmp_path / "two"),
                    "--start")
        assert again.returncode == 1 and "already running" in again.stderr
    out = cli("simulator", "hal-rig", "--dir", str(tmp_path / "rig"), "--stop")
    assert json.loads(out.stdout)["stopped"] is False     # stopped already


@pytest.mark.slow
@needs_linuxcnc
def test_a_rig_whose_halrun_was_killed_leaves_no_realtime_behind(tmp_path):
    """halrun ended by SIGKILL leaves its rtapi_app (in its own session): --stop ends it, so the
    next session does not meet "Realtime already running"."""
    import os
    import signal
    from machdr.simulator import halrig
    r = cli("simulator", "hal-rig", "--machine", "mcu5x", "--dir", str(tmp_path / "rig"), "--start",
            timeout=600)
    assert r.returncode == 0, r.stderr
    info = json.loads((tmp_path / "rig" / "halrun.pid").read_text())
    os.killpg(info["pid"], signal.SIGKILL)
    assert [h for _, h in halrig._rtapi_apps()] == [info["home"]]        # left behind
    out = cli("simulator", "hal-rig", "--dir", str(tmp_path / "rig"), "--stop")
    assert out.returncode == 0 and json.loads(out.stdout)["stopped"] is True, out.stderr
    assert halrig._rtapi_apps() == []
    from machdr.agent.hal import Hal
    assert not Hal().alive()                       # HAL's shared memory freed too


def test_hal_rig_without_start_writes_the_files(tmp_path):
    r = cli("simulator", "hal-rig", "--dir", str(tmp_path), "--machine", "mcu5x")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert (tmp_path / "rig.hal").is_file() and (tmp_path / "machdr_plant.comp").is_file()
    assert (tmp_path / "machdr_gate.comp").is_file() and doc["servo_hz"] == 10_000.0
    assert math.isclose(doc["servo_hz"], MCU.machine.sample_rate_hz)


def test_without_linuxcnc_the_driver_says_how_to_install_it(tmp_path):
    from machdr.agent.config import LinuxcncSection
    from machdr.agent.linuxcnc import LinuxCNCDriver
    from machdr.shared.errors import DriverError
    with pytest.raises(DriverError) as exc:
        LinuxCNCDriver(MCU, LinuxcncSection(bin_dir=str(tmp_path)))
    assert "apt-get install -y linuxcnc-uspace" in exc.value.oneline()


def test_the_linuxcnc_section_is_strict():
    from machdr.agent import config
    from machdr.shared.errors import ConfigError
    with pytest.raises(ConfigError, match="halcmd_path"):
        config.parse({"linuxcnc": {"halcmd_path": "/usr/bin"}})
    with pytest.raises(ConfigError, match="velocity_loop"):
        config.parse({"linuxcnc": {"axes": {"X": {"velocity_loop": "amp"}}}})


@needs_linuxcnc
def test_without_a_session_the_driver_says_how_to_start_one(tmp_path):
    from machdr.agent.config import LinuxcncSection
    from machdr.agent.hal import Hal
    from machdr.agent.linuxcnc import LinuxCNCDriver
    from machdr.shared.errors import DriverError
    if Hal().alive():
        pytest.skip("a HAL session is running on this computer")
    with pytest.raises(DriverError, match="no HAL session") as exc:
        LinuxCNCDriver(MCU, LinuxcncSection())
    assert "hal-rig" in exc.value.oneline()

"""Captures against the simulated TNC640: every axis and loop, FRF vs the analytic model, and the
safety envelope (abort, rest, gains restored, aborted file still written)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mcap.reader import make_reader

from machdr.shared import capturefile, frf, machine, model
from machdr.shared.errors import SafetyAbort
from machdr.agent import capture, config, drivers
from machdr.agent.replay import ReplayDriver, excitation_of

MCU = machine.load("mcu5x")


def _cfg(**limits):
    base = config.default()
    return base.model_copy(update={"limits": base.limits.model_copy(update=limits)})


def _capture(drv, axis, out, loops=("velocity", "position"), cfg=None, duration_s=2.0, **kw):
    cfg = cfg or config.default()
    st = drv.read_state(axis)
    plan = capture.plan_capture(drv.machine, axis, list(loops), cfg, drv.read_gains(axis),
                                st.position, duration_s=duration_s)
    plan.check()
    return plan, capture.run(drv, plan, out, **kw)


@pytest.fixture(scope="module")
def sim():
    with drivers.open_driver("sim", MCU, config.default(), seed=1) as d:
        yield d


@pytest.mark.parametrize("axis", list(MCU.axes))
def test_every_axis_both_loops(sim, axis, tmp_path):
    before = sim.read_gains(axis)
    plan, res = _capture(sim, axis, tmp_path)
    assert not res.aborted, res.reason
    assert res.samples == {"velocity": 20000, "position": 20000}
    assert sim.read_gains(axis) == before and not res.gains_restored
    cap = capturefile.read(res.path)
    assert cap.meta.axis == axis and cap.meta.gains == before and cap.meta.driver == "sim-tnc640"
    assert set(cap.meta.excitation) == {"velocity", "position"}
    for loop, rec in cap.recordings.items():
        assert len(rec) == 20000 and not rec.aborted
        pred = plan.loops[["velocity", "position"].index(loop)].prediction
        # the model's peak-current prediction holds within friction and noise
        assert np.max(np.abs(rec.current_a)) < 1.5 * pred.peak_current_a + 0.5
        assert np.max(np.abs(rec.current_a)) < MCU.axes[axis].current_limit_a
    with open(res.path, "rb") as f:
        counts = make_reader(f).get_summary().statistics.channel_message_counts
    assert sum(counts.values()) > 40  # series blocks, plot samples, meta, end


@pytest.mark.parametrize("axis", ["Y", "C"])
def test_h1_frf_matches_the_analytic_model(axis, tmp_path):
    with drivers.open_driver("sim", MCU, config.default(), realism=False) as d:
        _, res = _capture(d, axis, tmp_path, duration_s=3.0)
    cap = capturefile.read(res.path)
    ax = MCU.axes[axis]
    D, G = model.Drive.from_axis(ax), ax.gains
    for loop, rec in cap.recordings.items():
        y = rec.speed_rad_s if loop == "velocity" else rec.position - cap.meta.start_position
        est = frf.h1(rec.command, y, rec.sample_rate_hz)
        h = model.response(D, G, loop, True, 2 * math.pi * est.freq_hz)
        ok = (est.coherence > 0.95) & (est.freq_hz > 10) & (est.freq_hz < 1000)
        assert ok.sum() > 80, loop
        db = np.abs(20 * np.log10(np.abs(est.h[ok] / h[ok])))
        deg = np.abs(np.angle(est.h[ok] / h[ok], deg=True))
        assert db.max() < 0.5 and deg.max() < 3.0, (loop, db.max(), deg.max())


def test_frf_with_realism_on_is_still_close(sim, tmp_path):
    _, res = _capture(sim, "Y", tmp_path, loops=("velocity",), duration_s=3.0)
    rec = capturefile.read(res.path).recordings["velocity"]
    ax = MCU.axes["Y"]
    est = frf.h1(rec.command, rec.speed_rad_s, rec.sample_rate_hz)
    h = model.response(model.Drive.from_axis(ax), ax.gains, "velocity",
                       True, 2 * math.pi * est.freq_hz)
    ok = (est.coherence > 0.95) & (est.freq_hz > 10) & (est.freq_hz < 1000)
    assert np.median(np.abs(20 * np.log10(np.abs(est.h[ok] / h[ok])))) < 0.3


def test_precheck_refuses_a_plan_leaving_a_tiny_travel(tmp_path):
    text = machine._read("mcu5x")[0].replace("travel_mm = [-300.0, 300.0]", "travel_mm = [-5.2, 5.2]")
    p = tmp_path / "tiny.toml"
    p.write_text(text)
    m = machine.load(p)
    cfg = config.default().model_copy(update={"excitation": config.default().excitation.model_copy(
        update={"velocity": config.LoopExcitation(amplitude=5.0)})})
    with drivers.open_driver("sim", m, cfg) as d:
        plan = capture.plan_capture(m, "Y", ["velocity"], cfg, d.read_gains("Y"), 0.0,
                                    duration_s=2.0)
        with pytest.raises(SafetyAbort, match="predicted excursion"):
            plan.check()
        assert d.read_state("Y").position == 0.0  # nothing moved


def test_crossing_a_limit_aborts_restores_and_writes(tmp_path):
    # the plan passes (predicted 10 A < 0.6 x 40 A) but the run aborts at 0.1 x 40 A
    cfg = _cfg(current_fraction=0.1)
    with drivers.open_driver("sim", MCU, cfg, seed=2) as d:
        before = d.read_gains("Y")
        _, res = _capture(d, "Y", tmp_path, cfg=cfg)
        assert res.aborted and "current" in res.reason
        assert res.samples["velocity"] < 20000 and res.samples["position"] == 0
        assert d.read_gains("Y") == before
        st = d.read_state("Y")
        assert st.state == "idle" and abs(st.speed_rad_s) < 0.5
    cap = capturefile.read(res.path)
    assert cap.meta.aborted and "current" in cap.meta.reason
    assert cap.recordings["velocity"].aborted and "position" not in cap.recordings
    assert len(cap.recordings["velocity"]) == res.samples["velocity"]


def test_ctrl_c_and_errors_still_restore_and_write(tmp_path):
    with drivers.open_driver("sim", MCU, config.default(), seed=3) as d:
        before = d.read_gains("Y")

        def ctrl_c(loop, done, total):
            if done >= 5000:
                raise KeyboardInterrupt
        _, res = _capture(d, "Y", tmp_path / "a", progress=ctrl_c)
        assert res.interrupted and res.aborted and "Ctrl-C" in res.reason
        assert capturefile.read(res.path).meta.aborted
        assert d.read_gains("Y") == before

        ends = []

        def touch_then_fail(loop, done, total):
            ends.extend([loop] if done == total else [])
            if ends.count(loop) == 2:  # after excite returned: change a gain, fail like a bug
                d.write_gains("Y", before.model_copy(update={"kvp": before.kvp * 1.5}))
                raise RuntimeError("boom")
        with pytest.raises(RuntimeError, match="boom"):
            _capture(d, "Y", tmp_path / "b", progress=touch_then_fail)
        assert d.read_gains("Y") == before
        files = list((tmp_path / "b").glob("*.mcap"))
        assert len(files) == 1
        cap = capturefile.read(files[0])
        assert cap.meta.aborted and "boom" in cap.meta.reason and cap.end.gains_restored


def test_replay_driver_reproduces_a_capture(sim, tmp_path):
    _, res = _capture(sim, "X", tmp_path / "live")
    original = capturefile.read(res.path)
    rd = ReplayDriver(MCU, res.path)
    cfg = config.default()
    plan = capture.plan_capture(MCU, "X", ["velocity", "position"], cfg, rd.read_gains("X"),
                                rd.read_state("X").position, fixed=excitation_of(res.path))
    again = capture.run(rd, plan, tmp_path / "replayed", driver_name="replay")
    cap = capturefile.read(again.path)
    assert cap.meta.driver == "replay" and not cap.meta.aborted
    for loop in ("velocity", "position"):
        np.testing.assert_array_equal(cap.recordings[loop].position,
                                      original.recordings[loop].position)
    other = capture.plan_capture(MCU, "X", ["velocity"], cfg, rd.read_gains("X"), 0.0,
                                 duration_s=1.0)
    res2 = capture.run(rd, other, tmp_path / "bad")
    assert res2.aborted and "differs from the one recorded" in res2.reason

"""Tuning: reference systems, infeasibility with relaxation, independent python-control check,
properties (tightening never raises the bandwidth; gains always within bounds)."""

from __future__ import annotations

import json
import math

import pytest
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from machdr.cloud import crosscheck, engine, kpp, tune
from machdr.shared import circle, machine, margins, model
from machdr.shared.gains import GainArray
from machdr.shared.model import Drive

M = machine.load("mcu5x")


def setup(name, **lim):
    ax = M.axis(name)
    t = M.tuning_for(name)
    return (Drive.from_axis(ax), tune.Box.of(ax, t),
            tune.Constraints.from_tuning(t).relaxed(**lim))


def test_rigid_axis_without_damping_cannot_reach_a_0db_velocity_peak():
    d, box, lim = setup("C")
    at = tune.tune_axis(d, box, lim)
    assert [r["constraint"] for r in at.relaxed] == ["vel_peak_db"]
    need = at.relaxed[0]["needed"]
    assert 0 < need < 1.0
    assert "Bm" in at.relaxed[0]["reason"]
    best = at.best()
    assert best.velocity["peak_db"] > 0 and best.velocity["peak_db"] <= need + 1e-3
    # the report names it; nothing else is broken
    assert {i["constraint"] for i in best.infeasible} == {"vel_peak_db"}


def test_the_relaxation_is_the_smallest_one():
    """Slightly below the reported value the axis is still infeasible, at it feasible."""
    d, box, lim = setup("C")
    need = tune.tune_axis(d, box, lim).relaxed[0]["needed"]
    assert tune.joint(d, box, lim.relaxed(vel_peak_db=need))[0] is not None
    assert tune.joint(d, box, lim.relaxed(vel_peak_db=0.8 * need))[0] is None


def limits_hold(lim, ctl) -> dict:
    v, p = ctl["velocity"], ctl["position"]
    inf = lambda x: math.inf if x is None else x  # noqa: E731
    return {"vel_peak_db": v["peak_db"] <= lim["vel_peak_db"] + 0.01,
            "vel_gm_db": inf(v["gm_db"]) >= lim["vel_gm_db"] - 0.05,
            "vel_pm_deg": inf(v["pm_deg"]) >= lim["vel_pm_deg"] - 0.2,
            "pos_peak_db": p["peak_db"] <= lim["pos_peak_db"] + 0.01,
            "pos_gm_db": inf(p["gm_db"]) >= lim["pos_gm_db"] - 0.05,
            "pos_pm_deg": inf(p["pm_deg"]) >= lim["pos_pm_deg"] - 0.2,
            "bw_ratio": inf(v["bw_hz"]) / p["bw_hz"] >= lim["bw_ratio"] * (1 - 2e-3),
            "stable": v["stable"] and p["stable"]}


@pytest.fixture(scope="module")
def plant_doc():
    return engine.tune_machine(M, None, verify=True, circle=True)


def test_recommendation_meets_every_constraint_it_does_not_report(plant_doc):
    """Checked independently: python-control's margins of the recommended gains."""
    for a in plant_doc.axes:
        d = Drive.from_axis(M.axes[a.axis])
        ctl = crosscheck.check_with_control(d, a.after)
        reported = {i.constraint for i in a.infeasible}
        base = tune.Constraints.from_tuning(M.tuning_for(a.axis)).__dict__
        for c, ok in limits_hold(base, ctl).items():
            assert ok or c in reported, (a.axis, c, ctl)
        assert ctl["velocity"]["stable"] and ctl["position"]["stable"]
        assert a.verified["agree"], a.verified["diff"]


def test_group_is_synchronised_at_the_slowest_axis(plant_doc):
    g = plant_doc.groups[0]
    assert g.axes == ["X", "Y", "Z", "A", "C"]
    for a in plant_doc.axes:
        assert a.predicted["position"].bw_hz == pytest.approx(g.bw_hz, rel=2e-3)
    assert plant_doc.circle and plant_doc.circle[0]["plane"] == "XY"


def test_joint_beats_two_step_on_the_linear_axes(plant_doc):
    for a in plant_doc.axes[:3]:
        m = a.methods
        assert m["joint"].bw_hz > 1.5 * m["two-step"].bw_hz


def test_gm_limit_binds_exactly():
    """Lp is linear in Kpp: at the recommended Kpp the GM is at its limit (within tolerance)."""
    d, box, lim = setup("X")
    best = tune.tune_axis(d, box, lim).best()
    assert "pos_gm_db" in best.binding
    assert best.position["gm_db"] == pytest.approx(lim.pos_gm_db, abs=0.1)


def test_closed_form_kpp_limits_match_the_metrics():
    d, box, lim = setup("Y")
    w = 2 * math.pi * margins.grid_for(d, 10.0, fmin_hz=0.2, per_decade=tune.FINE_PER_DECADE)
    L1 = model.position_open(d, GainArray(1.0, 10.0, 1000.0), w)
    for kfun, name, val in ((kpp.k_gm, "gm_db", 15.0), (kpp.k_pm, "pm_deg", 80.0),
                            (kpp.k_peak, "peak_db", 0.5)):
        k = float(kfun(L1, val))
        got = getattr(margins.loop_metrics(d, GainArray(k, 10.0, 1000.0), "position"), name)
        assert float(got) == pytest.approx(val, abs=0.05 if name != "pm_deg" else 0.3), name


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(gm=st.floats(10.0, 25.0), extra=st.floats(0.5, 6.0))
def test_tightening_a_constraint_never_raises_the_bandwidth(gm, extra):
    d, box, lim = setup("A", vel_peak_db=0.5)
    loose = tune.tune_axis(d, box, lim.relaxed(pos_gm_db=gm), methods=("joint",)).best()
    tight = tune.tune_axis(d, box, lim.relaxed(pos_gm_db=gm + extra), methods=("joint",)).best()
    assert tight.bw_hz <= loose.bw_hz * (1 + 2e-3)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lo=st.floats(0.3, 0.9), hi=st.floats(1.1, 4.0), name=st.sampled_from(["X", "C"]))
def test_gains_always_within_bounds(lo, hi, name):
    ax = M.axis(name)
    t = M.tuning_for(name).model_copy(update={"gain_range": (lo, hi)})
    box = tune.Box.of(ax, t)
    at = tune.tune_axis(Drive.from_axis(ax), box, tune.Constraints.from_tuning(t))
    for des in at.designs.values():
        if des.gains:
            assert box.contains(GainArray(**des.gains), rel=1e-9), des.gains


# A linear axis whose 0 dB velocity peak is out of reach by a hair (0.02 dB at 0.4 ms dead time):
# the relaxed region is smaller than one cell of the first grid. Found by an independent check,
# which once got the capture-time gains back with a +1.1 dB peak and a group bandwidth of 0 Hz.
TIGHT = """
[machine]
id = "tight"
name = "tight 4 kHz axis"
sample_rate_hz = 4000
sync_groups = []
[axes.Y]
kind = "linear"
lead_mm = 12.0
kt = 1.5
delay_s = 0.0004
[axes.Y.plant]
jm = 0.01
bm = 0.02
mt = 300.0
ct = 15000.0
k = 1.7e8
[axes.Y.gains]
kpp = 35.0
kvp = 3.0
kvi = 250.0
"""


def test_a_tiny_relaxed_region_is_found_not_the_before_gains():
    import tomllib
    m = machine.parse(tomllib.loads(TIGHT), "tight.toml")
    design = engine.tune_machine(m)
    ax = design.axes[0]
    assert not ax.after.same(ax.before)
    assert design.groups[0].bw_hz > 1.0
    relaxed = {i.constraint: i for i in ax.infeasible}
    assert set(relaxed) == {"vel_peak_db"} and relaxed["vel_peak_db"].needed < 0.1
    # the design meets the relaxation it reports and every other limit (exact metrics)
    d, g = Drive.from_axis(m.axes["Y"]), ax.after
    vel, pos = (margins.loop_metrics(d, g, lp) for lp in ("velocity", "position"))
    assert float(vel.peak_db) <= relaxed["vel_peak_db"].needed + 1e-3
    assert float(vel.gm_db) >= 10 - 0.05 and float(vel.pm_deg) >= 45 - 0.3
    assert float(pos.gm_db) >= 15 - 0.05 and float(pos.pm_deg) >= 45 - 0.3
    assert float(pos.peak_db) <= 0.01 and float(vel.bw_hz) >= 3 * float(pos.bw_hz) * 0.999


def test_tracking_without_feedforward_is_the_closed_position_loop(plant_doc):
    """predicted.tracking from an independent evaluation: T = L_p/(1 + L_p) at ω = v/R (here
    the model's open position loop), the bandwidth the position loop's (bisected there)."""
    R, v = 0.010, 0.100   # the default circle test: 10 mm at 6000 mm/min
    w = np.array([v / R])
    for a in plant_doc.axes:
        d = a.model.drive()
        for g, pred in ((a.after, a.predicted), (a.before, a.predicted_before)):
            lp = model.position_open(d, g, w)[0]
            t = lp / (1 + lp)
            tr = pred["tracking"]
            assert tr.circle_radial_um == pytest.approx(1e6 * R * abs(abs(t) - 1), rel=1e-9)
            assert tr.following_um == pytest.approx(1e6 * R * abs(1 - t), rel=1e-9)
            assert tr.bw_hz == pytest.approx(pred["position"].bw_hz, rel=2e-3)
            assert -0.01 < tr.peak_db <= pred["position"].peak_db + 1e-6
    c = {x["plane"]: x for x in plant_doc.circle}["XY"]
    assert (c["radius_mm"], c["feed_mm_min"]) == (10.0, 6000.0)


def test_the_circle_test_options_reach_the_prediction(capsys):
    from machdr.cloud.cli import main

    from tests.testkit import run_main
    rc, out, _ = run_main(main, capsys, "tune", "--no-verify", "--structure", "p-pi", "--circle-radius-mm", "20",
                          "--circle-feed-mm-min", "3000", "--json")
    doc = json.loads(out)
    assert rc == 0 and {(c["radius_mm"], c["feed_mm_min"]) for c in doc["circle"]} == {(20.0, 3000.0)}
    x = next(a for a in doc["axes"] if a["axis"] == "X")
    d = M.axes["X"]
    t = model.position_closed(Drive.from_axis(d), engine.Gains(**x["after"]), np.array([0.05 / 0.02]))[0]
    assert x["predicted"]["tracking"]["following_um"] == pytest.approx(1e6 * 0.02 * abs(1 - t), rel=1e-9)


# --- the full structure: a notch and the feedforward designed with the gains ----------------------

@pytest.fixture(scope="module")
def full_and_ppi():
    return (engine.tune_machine(M, None, verify=True, circle=True, structure="full"),
            engine.tune_machine(M, None, verify=False, circle=True, structure="p-pi"))


def test_p_pi_is_the_three_gain_design(full_and_ppi):
    _, ppi = full_and_ppi
    held = engine.tune_machine(M, None, verify=False, circle=False)   # mcu5x has none to hold
    for a, b in zip(ppi.axes, held.axes):
        assert a.after == b.after and not a.after.filters and a.after.vel_ff == 0


def test_full_design_meets_every_constraint_with_its_filters_in_the_loops(full_and_ppi):
    full, ppi = full_and_ppi
    assert full.groups[0].bw_hz >= ppi.groups[0].bw_hz - 1e-9   # never below the p-pi design
    for a in full.axes:
        t = M.tuning_for(a.axis)
        d = a.model.drive()
        ctl = crosscheck.check_with_control(d, a.after)   # python-control, with the filters
        lim = tune.Constraints.from_tuning(t).__dict__
        held = limits_hold(lim, ctl)
        relaxed = {i.constraint for i in a.infeasible}
        assert all(ok or k in relaxed for k, ok in held.items()), (a.axis, held)
        tr = circle.tracking_figures(d, a.after, margins.grid_for(d), 0.01, 0.1)
        assert tr["peak_db"] <= t.tracking_peak_db + 0.01, a.axis
        assert tr["following_um"] == pytest.approx(a.predicted["tracking"].following_um, rel=1e-9)


def test_full_design_cuts_the_circle_errors(full_and_ppi):
    """Against the p-pi design of the same machine (bench/bench_feedforward.py has the figures)."""
    full, ppi = full_and_ppi
    for a, b in zip(full.axes, ppi.axes):
        f, p = a.predicted["tracking"], b.predicted["tracking"]
        assert f.circle_radial_um < p.circle_radial_um / 10, a.axis   # issue 14's targets
        assert f.following_um < p.following_um / 3, a.axis
    notched = [a.axis for a in full.axes if a.after.filters]
    assert notched == ["Y"], notched   # Y's table mode (54 Hz) bounds the group: with the notch its
    # gains keep margins at the group bandwidth, which its feedforward uses


def test_feedforward_of_an_ideal_rigid_axis_is_the_inverse_model():
    """No current-loop lag, no delay, a rigid axis: vel_ff = 1 and acc_ff = Je/kt follow exactly."""
    from machdr.cloud import feedforward as ff
    ax = M.axes["C"]
    d = Drive.from_axis(ax).replace(current_loop_hz=1e9, delay_s=0.0)
    g = ax.gains
    bounds = {"vel_ff": (0, 1), "acc_ff": (0, 10), "vis_ff": (0, 10), "ff_time_s": (0, 0.05)}
    f = ff.design(d, g, circle.CircleTest(0.01, 0.1), 0.5, bounds)
    acc, vis = ff.ideal(d)
    assert f.vel_ff == 1.0 and f.acc_ff == pytest.approx(acc, rel=0.05) and f.ff_time_s == 0
    assert f.following_um < 0.05 * circle.axis_figures(circle.tracking_response(d, g, 10.0), 0.01)["following_um"]


def test_full_design_draws_a_rounder_circle_on_the_simulator(full_and_ppi):
    """Matched tracking: on the simulated TNC640 (friction, quantisation, noise) the XY circle of
    R 10 mm at 6000 mm/min is rounder than with the p-pi gains (measured: 368 -> 11 um)."""
    from machdr.simulator.cli import virtual_circle
    full, ppi = full_and_ppi
    roundness = {}
    for name, doc in (("full", full), ("p-pi", ppi)):
        g = {a.axis: a.after for a in doc.axes if a.axis in "XY"}
        roundness[name] = virtual_circle(M, "XY", g, radius_mm=10.0, feed_mm_min=6000.0, periods=1,
                                         seed=1)["roundness_um"]
    assert roundness["full"] < roundness["p-pi"] / 10, roundness

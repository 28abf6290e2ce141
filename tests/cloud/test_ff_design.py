"""The feedforward design of `tune --structure full` (cloud/feedforward.py; docs/tuning.md,
"Filters and feedforward"): its affine tracking pieces against the model, its peak against the
prediction's, its objective (following error with the radial error driven to ~0), and the
group's bandwidth and notch choice."""

from __future__ import annotations

import math

import numpy as np
import pytest

from machdr.cloud import crosscheck, engine, tune
from machdr.cloud import feedforward as ff
from machdr.shared import circle, machine, margins, model
from machdr.shared.axismodel import AxisModel
from machdr.shared.gains import FF_NAMES, Notch, ff_bounds

M = machine.load("mcu5x")
TEST = circle.DEFAULT_TEST


def _plant(name):
    return AxisModel.from_axis(name, M.axes[name]).drive()


@pytest.mark.parametrize("name", list(M.axes))
def test_pieces_are_the_models_tracking_response(name):
    """T = T0 + (v·K1 + a·K2 + b·K3)/(1 + τ·s) equals model.tracking, filters included."""
    d, g = _plant(name), M.axes[name].gains.update(filters=(Notch(freq_hz=60.0, bandwidth_hz=20.0,
                                                                  depth_db=-20.0),))
    w = 2 * math.pi * np.geomspace(0.1, 3000.0, 80)
    t0, k = ff.pieces(d, g, w)
    acc, vis = ff.ideal(d)
    for v, a, b, tau in ((0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 1.0, 0.0), (0.7, 1.3, 0.4, 0.012)):
        t = t0 + (v * k[0] + a * k[1] + b * k[2]) / (1 + tau * 1j * w)
        want = model.tracking(d, g.update(vel_ff=v, acc_ff=a * acc, vis_ff=b * vis, ff_time_s=tau), w)
        assert np.max(np.abs(t - want)) < 1e-12


@pytest.fixture(scope="module")
def full():
    return engine.tune_machine(M, None, verify=False, circle=False, structure="full")


@pytest.mark.parametrize("name", list(M.axes))
def test_design_meets_the_peak_as_predicted_and_reports_the_models_figures(full, name):
    a = next(x for x in full.axes if x.axis == name)
    d, g = a.model.drive(), a.after.update(**{n: 0.0 for n in FF_NAMES if n != "coulomb_ff"})
    limit = M.tuning_for(name).tracking_peak_db
    f = ff.design(d, g, TEST, limit, ff_bounds(M.axes[name]))
    fig = circle.tracking_figures(d, g.update(**f.settings()), margins.grid_for(d), TEST.radius_m,
                                  TEST.feed_m_s)
    assert fig["peak_db"] <= limit + 1e-3 and f.peak_db == pytest.approx(fig["peak_db"], abs=0.01)
    assert f.following_um == pytest.approx(fig["following_um"], rel=1e-9)
    assert f.radial_um == pytest.approx(fig["circle_radial_um"], rel=1e-6, abs=1e-9)


def test_the_radial_error_is_driven_to_about_zero(full):
    """A lag only shifts the contour in time; the radial error is the contour error: on every
    axis it is below 1 % of the following error or 1 µm (the p-pi design's is about 8 %)."""
    for a in full.axes:
        tr = a.predicted["tracking"]
        assert tr.circle_radial_um < max(0.01 * tr.following_um, 1.0), (a.axis, tr)


def test_a_tighter_peak_never_follows_better():
    """The search is monotone where it should be: the allowed peak is a constraint."""
    d, g = _plant("X"), M.axes["X"].gains
    got = [ff.design(d, g, TEST, p, ff_bounds(M.axes["X"])) for p in (0.1, 0.5, 2.0)]
    scores = [ff.score(f) for f in got]
    assert scores[0] >= scores[1] >= scores[2], scores
    assert [f.peak_db <= p + 1e-9 for f, p in zip(got, (0.1, 0.5, 2.0))] == [True] * 3


def test_no_feedforward_when_the_feedback_alone_exceeds_the_peak():
    d, g = _plant("Y"), M.axes["Y"].gains
    closed = circle.tracking_figures(d, g, margins.grid_for(d), TEST.radius_m, TEST.feed_m_s)["peak_db"]
    assert ff.design(d, g, TEST, closed - 0.5, ff_bounds(M.axes["Y"])) is None


def test_the_group_keeps_the_p_pi_bandwidth_and_the_notch_where_it_helps_the_feedforward(full):
    ppi = engine.tune_machine(M, None, verify=False, circle=False, structure="p-pi")
    assert full.groups[0].bw_hz == pytest.approx(ppi.groups[0].bw_hz, rel=1e-9)
    y_full = next(a for a in full.axes if a.axis == "Y")
    y_ppi = next(a for a in ppi.axes if a.axis == "Y")
    assert [f.freq_hz for f in y_full.after.filters] == [pytest.approx(ff.table_mode_hz(y_full.model.drive()))]
    peak = M.tuning_for("Y").tracking_peak_db
    d, b = y_full.model.drive(), ff_bounds(M.axes["Y"])
    with_notch = ff.design(d, y_full.after, TEST, peak, b)
    without = ff.design(d, y_ppi.after, TEST, peak, b)
    assert ff.score(with_notch) < ff.score(without)
    assert y_full.predicted["position"].bw_hz == pytest.approx(ppi.groups[0].bw_hz, rel=2e-3)


def test_matched_axes_track_alike(full):
    """The group's linear axes track the circle test as the worst-following one does: their
    T(jω) differ by less than 3 % of the following error (the contour stays round; measured 2.2 %:
    Y, at its own limit, cannot reach X's tracking exactly)."""
    w = circle.omega_rad_s(TEST.radius_m, TEST.feed_m_s)
    t = {a.axis: circle.tracking_response(a.model.drive(), a.after, w) for a in full.axes
         if M.axes[a.axis].kind == "linear"}
    worst = max(t.values(), key=lambda x: abs(1 - x))
    for name, x in t.items():
        assert abs(x - worst) < 0.03 * abs(1 - worst), (name, 1e6 * TEST.radius_m * abs(x - worst))


def test_the_synchronised_group_still_meets_every_constraint_with_the_notch(full):
    for a in full.axes:
        lim = tune.Constraints.from_tuning(M.tuning_for(a.axis))
        ctl = crosscheck.check_with_control(a.model.drive(), a.after)
        relaxed = {i.constraint for i in a.infeasible}
        for loop, key in (("velocity", "vel"), ("position", "pos")):
            m = ctl[loop]
            assert m["stable"], a.axis
            if f"{key}_peak_db" not in relaxed:
                assert m["peak_db"] <= getattr(lim, f"{key}_peak_db") + 0.01, (a.axis, loop)
            assert m["gm_db"] is None or m["gm_db"] >= getattr(lim, f"{key}_gm_db") - 0.1, (a.axis, loop)
            assert m["pm_deg"] is None or m["pm_deg"] >= getattr(lim, f"{key}_pm_deg") - 0.5, (a.axis, loop)


def test_a_notch_added_for_the_feedforward_is_in_the_predicted_loops():
    """Where the feedforward step adds a notch to an axis it does not re-tune, the axis's
    predicted loop metrics are recomputed with it, so python-control's check (with the filters)
    agrees with them."""
    ax, t = M.axes["X"], M.tuning_for("X")
    d, box, lim = _plant("X"), tune.Box.of(ax, t), tune.Constraints.from_tuning(t)
    cand = tune.Candidate(d, box, tune.tune_axis(d, box, lim), ax.gains)
    design = cand.tuning.best()
    fr = ff.table_mode_hz(d)
    after = engine.Gains(**design.gains).update(
        filters=(Notch(freq_hz=fr, bandwidth_hz=0.3 * fr, depth_db=-20.0),), vel_ff=0.8)
    assert not crosscheck.check_with_control(d, after, design)["agree"]    # the stale prediction
    redone = engine._refiltered(cand, design, after)
    assert crosscheck.check_with_control(d, after, redone)["agree"]
    pos = margins.loop_metrics(d, after, "position").as_dict()
    assert redone.position["peak_db"] == pytest.approx(pos["peak_db"], abs=1e-9)
    assert engine._refiltered(cand, design, engine.Gains(**design.gains)) is design

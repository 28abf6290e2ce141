"""Robust design (issue 18): the cases a design must hold on, the worst case of each metric, and
the limits tightened until a design on the nominal plant meets them on every case."""

from __future__ import annotations

import math

import pytest

from machdr.cloud import robust, tune
from machdr.shared import margins
from machdr.shared.gains import Gains
from machdr.shared.model import Drive

from tests.simulator.simhelp import MCU5X, with_axis

Y = MCU5X.axes["Y"]
LO, HI = Y.travel_mm
K_AT = [[LO, 0.7 * Y.plant.k], [0.5 * (LO + HI), Y.plant.k], [HI, 1.3 * Y.plant.k]]
VARIED = with_axis(MCU5X, "Y", plant={**Y.plant.model_dump(), "k_at": K_AT,
                                       "mt_payload_kg": (0.0, 250.0)})


def test_cases_span_the_positions_payloads_and_the_models_errors():
    ax = VARIED.axes["Y"]
    d = Drive.from_axis(ax)
    cs = robust.cases(ax, d, {"jm": 0.001, "k": 1e6})
    labels = [c.label for c in cs]
    assert labels[0] == "nominal" and len(labels) == len(set(labels))
    # 3 positions x 2 payloads, less the nominal (mid, empty), and jm, k at +-2 sigma
    assert len(cs) == 1 + 5 + 4
    ends = {c.position_mm: float(c.drive.k) for c in cs if c.payload_kg == 0 and c.position_mm is not None}
    assert ends[LO] == pytest.approx(0.7 * Y.plant.k) and ends[HI] == pytest.approx(1.3 * Y.plant.k)
    heavy = [c for c in cs if c.payload_kg == 250.0]
    assert heavy and all(float(c.drive.mt) == pytest.approx(Y.plant.mt + 250.0) for c in heavy)
    k_up = next(c for c in cs if c.label == "k+2σ")
    assert float(k_up.drive.k) == pytest.approx(Y.plant.k + 2e6)
    # a rotary axis from the machine file has only its nominal plant
    assert [c.label for c in robust.cases(MCU5X.axes["A"], Drive.from_axis(MCU5X.axes["A"]))] == ["nominal"]


def test_worst_is_the_worst_of_each_metric_over_the_cases():
    ax = VARIED.axes["Y"]
    cs = robust.cases(ax, Drive.from_axis(ax))
    w = robust.worst(cs, ax.gains)
    each = [margins.loop_metrics(c.drive, ax.gains, "position").as_dict() for c in cs]
    assert w["position"]["gm_db"] == pytest.approx(min(m["gm_db"] for m in each))
    assert w["position"]["peak_db"] == pytest.approx(max(m["peak_db"] for m in each))
    assert w["position"]["case"]["gm_db"] in [c.label for c in cs]


def _never_breaks(cs, g: Gains, lim) -> bool:
    return not robust.deficits(robust.worst(cs, g), lim)


def test_the_nominal_design_breaks_a_limit_somewhere_the_robust_one_nowhere():
    ax = VARIED.axes["Y"]
    d = Drive.from_axis(ax)
    t = VARIED.tuning_for("Y")
    lim, box = tune.Constraints.from_tuning(t), tune.Box.of(ax, t)
    cs = robust.cases(ax, d)
    nominal = Gains(**tune.tune_axis(d, box, lim).best().gains)
    assert not _never_breaks(cs, nominal, lim)            # a design on its limits breaks them
    tuning, rounds, w = robust.robust_tuning(d, box, lim, cs)
    g = Gains(**tuning.best().gains)
    assert rounds >= 1 and _never_breaks(cs, g, lim), w
    # ... at a price in bandwidth, reported, and not more than the cases require
    bw_nom, bw_rob = tune.tune_axis(d, box, lim).best().bw_hz, tuning.best().bw_hz
    assert 0.5 * bw_nom < bw_rob <= bw_nom * (1 + 1e-6)


def test_one_case_is_the_plain_tuning():
    ax = MCU5X.axes["X"]
    d = Drive.from_axis(ax)
    t = MCU5X.tuning_for("X")
    lim, box = tune.Constraints.from_tuning(t), tune.Box.of(ax, t)
    tuning, rounds, w = robust.robust_tuning(d, box, lim, robust.cases(ax, d))
    assert rounds == 0 and w is None
    assert tuning.best().gains == tune.tune_axis(d, box, lim).best().gains
    assert math.isfinite(tuning.best().bw_hz)

"""Robust design (issue 18): the cases a design must hold on, the worst case of each metric, and
the limits tightened until a design on the nominal plant meets them on every case."""

from __future__ import annotations

import math

import pytest

from machdr.cloud import robust, tune
from machdr.shared import machine, margins
from machdr.shared.gains import Gains
from machdr.shared.model import Drive
from machdr.shared.schedule import drive_at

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
    # 3 positions x 2 payloads (the nominal is mid, empty), each with jm, k at +-2 sigma
    assert len(cs) == 6 * (1 + 4)
    soft_k = next(c for c in cs if c.label == f"x {LO:g} mm, k+2σ")
    assert soft_k.about == f"x {LO:g} mm" and soft_k.position_mm == LO
    assert float(soft_k.drive.k) == pytest.approx(0.7 * (Y.plant.k + 2e6))   # K's error scales with K
    ends = {c.position_mm: float(c.drive.k) for c in cs
            if c.payload_kg == 0 and c.position_mm is not None and c.perturbed is None}
    assert ends[LO] == pytest.approx(0.7 * Y.plant.k) and ends[HI] == pytest.approx(1.3 * Y.plant.k)
    heavy = [c for c in cs if c.payload_kg == 250.0]
    assert heavy and all(float(c.drive.mt) == pytest.approx(Y.plant.mt + 250.0) for c in heavy)
    k_up = next(c for c in cs if c.label == "k+2σ")
    assert k_up.about == "nominal" and k_up.delta == ("k", pytest.approx(2e6))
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


def test_tune_machine_holds_every_limit_on_every_case_and_says_so():
    from machdr.cloud import engine
    d = engine.tune_machine(VARIED, None, verify=False, circle=False, structure="full")
    y = next(a for a in d.axes if a.axis == "Y")
    w = y.predicted["worst"]
    lim = tune.Constraints.from_tuning(VARIED.tuning_for("Y"))
    assert w.cases == len(y.cases) == 6 and y.cases[0]["label"] == "nominal"
    assert w.position.gm_db >= lim.pos_gm_db - 0.01 and w.velocity.gm_db >= lim.vel_gm_db - 0.01
    assert w.position.peak_db <= lim.pos_peak_db + 0.01 and w.velocity.peak_db <= lim.vel_peak_db + 0.01
    assert w.position.pm_deg >= lim.pos_pm_deg - 0.1 and w.velocity.pm_deg >= lim.vel_pm_deg - 0.1
    assert w.case["position.gm_db"] in {c["label"] for c in y.cases}
    # the same, checked independently on the plants the cases stand for, at the final settings
    for c in robust.cases(VARIED.axes["Y"], Drive.from_axis(VARIED.axes["Y"])):
        m = margins.loop_metrics(c.drive, y.after, "position").as_dict()
        assert m["gm_db"] >= lim.pos_gm_db - 0.01, c.label
    # axes without k_at or a payload carry no worst case: their results are the plain design's
    assert all("worst" not in a.predicted and not a.cases for a in d.axes if a.axis != "Y")


def test_robust_sigma_adds_the_models_errors_as_cases(tmp_path):
    from machdr.cloud import engine
    from tests.cloud.tunekit import capture
    m = MCU5X
    ident = engine.identify_captures(m, [capture(m, "X", tmp_path).written.capture])
    data = m.model_dump()
    data["tuning"] = {**(data.get("tuning") or {}), "robust_sigma": 2.0}
    sig = machine.parse(data, "<robust>")
    x = next(a for a in engine.tune_machine(sig, ident, verify=False, circle=False,
                                              structure="p-pi").axes if a.axis == "X")
    labels = {c["label"] for c in x.cases}
    assert {"jm+2σ", "jm-2σ", "k+2σ", "k-2σ"} <= labels and "worst" in x.predicted
    plain = next(a for a in engine.tune_machine(m, ident, verify=False, circle=False,
                                                structure="p-pi").axes if a.axis == "X")
    assert not plain.cases                        # off by default


def test_a_model_identified_off_mid_travel_is_carried_from_where_it_was_taken():
    # a plan ends at the stiff end: its newest model is the plant there, with a payload on
    ax = VARIED.axes["Y"]
    there = drive_at(Drive.from_axis(ax), ax, 0.25, 100.0)
    cs = robust.cases(ax, there, at=(0.25, 100.0))
    assert cs[0].label == "nominal" and cs[0].position_mm == pytest.approx(250.0)
    by = {(c.position_mm, c.payload_kg): c.drive for c in cs[1:]}
    assert len(by) == 6                    # 3 positions x 2 payloads: none is the nominal's place
    for (x, m), d in by.items():           # each is the true plant at that place
        assert float(d.k) == pytest.approx(ax.plant.k_at_m(x * 1e-3)), (x, m)
        assert float(d.mt) == pytest.approx(Y.plant.mt + m), (x, m)


def test_measured_plants_are_cases_and_the_design_holds_on_them(tmp_path):
    # captures at three positions of a screw with K +-30 %, on a machine file that does not know
    # it (no k_at): the plants measured off the newest capture's position are cases too
    from machdr.cloud import engine
    from machdr.agent.capture import AxisCapture
    from machdr.agent.config import AgentConfig
    from machdr.simulator.tnc640 import SimulatedTNC640
    truth = with_axis(MCU5X, "Y", plant={**Y.plant.model_dump(), "k_at": K_AT})
    caps = []
    for x in (-0.25, 0.0, 0.25):
        with SimulatedTNC640(truth, realism=True, seed=3) as sim:
            caps.append(AxisCapture(truth, "Y", ["velocity", "position"], AgentConfig(), position=x,
                                    duration_s=2.5).run(sim, tmp_path).written.capture)
    ids = engine.identify_captures(MCU5X, caps)
    meas = engine.identify_positions(MCU5X, caps)
    assert ids[0].position == pytest.approx(0.25, abs=1e-5)
    assert sorted(round(i.position, 3) for i in meas["Y"]) == [-0.25, 0.0]
    design = engine.tune_machine(MCU5X, ids, verify=False, circle=False, structure="p-pi", measured=meas)
    y = next(a for a in design.axes if a.axis == "Y")
    assert [c["label"] for c in y.cases] == ["nominal", "measured 0 mm", "measured -250 mm"]
    # K along the travel as measured: +60 % (k_at 0.7 -> 1.3 k), which the machine file does not say
    k = y.stiffness
    assert k["positions_mm"] == pytest.approx([-250, 0, 250], abs=0.01)
    assert k["variation_over_travel"] == pytest.approx(0.6, abs=3 * k["variation_stderr"] + 0.02)
    assert k["machine_file_variation"] == 0.0 and "has no k_at" in k["warnings"][0]
    assert float(k["k_at"][0][1]) == pytest.approx(0.7 * Y.plant.k, rel=0.03)
    lim = tune.Constraints.from_tuning(MCU5X.tuning_for("Y"))
    for x_m in (-0.25, 0.0, 0.25):        # the true plant where it was measured
        d = drive_at(Drive.from_axis(truth.axes["Y"]), truth.axes["Y"], x_m)
        gm = margins.loop_metrics(d, y.after, "position").as_dict()["gm_db"]
        assert gm >= lim.pos_gm_db - 0.05, x_m
    # the newest model alone gives a design that breaks the margin at the soft position
    alone = next(a for a in engine.tune_machine(MCU5X, ids, verify=False, circle=False,
                                                structure="p-pi").axes if a.axis == "Y")
    soft = drive_at(Drive.from_axis(truth.axes["Y"]), truth.axes["Y"], -0.25)
    assert margins.loop_metrics(soft, alone.after, "position").as_dict()["gm_db"] < lim.pos_gm_db - 1.0


STDERR = {"jm": 2e-4 * Y.plant.jm, "bm": 1e-3 * Y.plant.bm, "mt": 0.02 * Y.plant.mt,
          "ct": 0.02 * Y.plant.ct, "k": 0.02 * Y.plant.k}      # as a capture with 10x noise gives


def test_the_worst_case_includes_the_box_corner_where_errors_add_up():
    ax = VARIED.axes["Y"]
    d = Drive.from_axis(ax)
    cs = robust.cases(ax, d, STDERR)
    g = Gains(**tune.tune_axis(d, tune.Box.of(ax, VARIED.tuning_for("Y")),
                               tune.Constraints.from_tuning(VARIED.tuning_for("Y"))).best().gains)
    w = robust.worst(cs, g)
    where = w["position"]["case"]["gm_db"]
    # K down and Mt up both lower the table mode: the corner is worse than either alone
    assert "corner" in where and "k-2σ" in where and "mt+2σ" in where, where
    alone = min(margins.loop_metrics(c.drive, g, "position").gm_db for c in cs)
    assert w["position"]["gm_db"] < alone - 0.05
    assert w["position"]["cases"] > len(cs)


def test_no_plant_inside_the_box_at_any_place_breaks_a_limit_of_the_robust_design():
    # the "a perturbed plant inside the box never breaks a limit": every corner and
    # random points of the +-2 sigma box, at every position and payload of the cases
    import itertools
    import numpy as np
    from machdr.cloud import engine
    from machdr.cloud.identification import Identification
    data = VARIED.model_dump()
    data["tuning"] = {**(data.get("tuning") or {}), "robust_sigma": 2.0}
    m = machine.parse(data, "<robust box>")
    ax = m.axes["Y"]
    p = ax.plant
    ident = Identification(axis="Y", kind="linear", fit_error=0.01, coherence_mean=0.99,
                           params={"jm": p.jm, "bm": p.bm, "mt": p.mt, "ct": p.ct, "k": p.k},
                           stderr=STDERR, gains=ax.gains, mt_source="fitted", position=0.0)
    y = next(a for a in engine.tune_machine(m, [ident], verify=False, circle=False,
                                            structure="p-pi").axes if a.axis == "Y")
    lim = tune.Constraints.from_tuning(m.tuning_for("Y"))
    known = {i.constraint for i in y.infeasible}
    rng = np.random.default_rng(1)
    names = list(STDERR)
    signs = [np.array(s, float) for s in itertools.product((-1, 1), repeat=len(names))]
    signs += list(rng.uniform(-1, 1, (40, len(names))))
    d = Drive.from_axis(ax)
    places = [c for c in robust.cases(ax, d) if c.perturbed is None]
    assert len(places) == 6
    for c in places:
        for sg in signs:
            kw = {n: float(getattr(c.drive, n)) + 2 * x * STDERR[n] * (float(c.drive.k) / p.k if n == "k" else 1)
                  for n, x in zip(names, sg)}
            miss = robust.deficits(robust.worst([robust.Case("x", c.drive.replace(**kw))], y.after), lim)
            assert not {k: v for k, v in miss.items() if k not in known}, (c.label, sg, miss)


@pytest.mark.parametrize("key, value, match", [
    ("stderr.k", float("nan"), "stderr.k"), ("stderr.k", float("inf"), "stderr.k"),
    ("stderr.jm", 1e300, "stderr.jm"), ("stderr.k", -5e5, "stderr.k"),
    ("position", float("nan"), "position"), ("payload_kg", -50.0, "payload_kg"),
    ("payload_kg", 1000.0, "not below the identified table mass")])
def test_a_models_files_errors_and_place_are_checked_in_one_line(key, value, match):
    # the robust design perturbs a model by its errors and carries it from its place: a NaN
    # would silently drop a case, 1e300 break the numerics, a payload above Mt undo nothing
    from machdr.cloud.identification import Identification
    from machdr.shared.errors import ModelError
    p = Y.plant
    doc = {"axis": "Y", "kind": "linear", "fit_error": 0.01, "coherence_mean": 0.99,
           "params": {"jm": p.jm, "bm": p.bm, "mt": p.mt, "ct": p.ct, "k": p.k},
           "stderr": dict(STDERR), "gains": Y.gains.model_dump(), "position": 0.0}
    assert Identification.parse(doc).position == 0.0
    # a damping of ~0 (a rotary table without friction) has an error far above its value: fine
    ok = {**doc, "params": {**doc["params"], "bm": 8e-19}, "stderr": {**STDERR, "bm": 1.3e-3}}
    assert Identification.parse(ok).params["bm"] == 8e-19
    table, _, name = key.rpartition(".")
    (doc[table] if table else doc)[name] = value
    with pytest.raises(ModelError, match=match):
        Identification.parse(doc)


def test_a_models_position_in_mm_is_refused():
    from machdr.cloud import engine
    from machdr.cloud.identification import Identification
    from machdr.shared.errors import ModelError
    p = Y.plant
    ident = Identification(axis="Y", kind="linear", fit_error=0.01, coherence_mean=0.99,
                           params={"jm": p.jm, "bm": p.bm, "mt": p.mt, "ct": p.ct, "k": p.k},
                           stderr=STDERR, gains=Y.gains, position=250.0)    # 250 mm meant
    with pytest.raises(ModelError, match="off the travel"):
        engine.plants(VARIED, [ident])


def test_a_damping_whose_box_reaches_below_zero_is_checked_at_zero():
    ax = MCU5X.axes["A"]
    d = Drive.from_axis(ax)
    cs = {c.label: c for c in robust.cases(ax, d, {"bm": 2 * float(d.bm)})}
    assert float(cs["bm-2σ"].drive.bm) == 0.0 and cs["bm-2σ"].delta == ("bm", -float(d.bm))
    assert float(cs["bm+2σ"].drive.bm) == pytest.approx(5 * float(d.bm))

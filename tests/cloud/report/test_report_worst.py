"""The worst case of a robust design (issue 18) in the report's HTML and in the dashboard's JSON
(the review before approval and the axis page): beside the nominal metrics, which case gave
each worst, how many cases; nothing where the design has no worst case."""

from __future__ import annotations

import pytest

from machdr.cloud import engine
from machdr.cloud.dashboard import approval
from machdr.cloud.reportpage import AxisPart, _axis_html

from tests.cloud.test_robust import VARIED

REC = {"seq": 1, "rec_id": "r0", "created_at": 0.0, "status": "pending"}


@pytest.fixture(scope="module")
def robust():
    """The p-pi design of a machine whose Y screw is ±30 % stiff across travel with a 0-250 kg
    payload (6 cases), as the history stores it."""
    return {a["axis"]: a for a in engine.tune_machine(VARIED, verify=False, circle=False,
                                                      structure="p-pi").model_dump(mode="json")["axes"]}


def test_the_report_shows_the_worst_case_beside_the_nominal(robust):
    y = robust["Y"]
    w = y["predicted"]["worst"]
    html = _axis_html(AxisPart(axis="Y", kind="linear", tuned=y, rec=REC))
    assert "<h3>Worst case</h3>" in html and f"worst of {w['cases']} cases" in html
    assert f"{w['position']['gm_db']:.2f}" in html and f"{y['predicted']['position']['gm_db']:.2f}" in html
    assert w["case"]["position.gm_db"] in html and "x -300 mm, payload 250 kg" in html
    for c in y["cases"]:
        assert c["label"] in html
    assert f"price of robustness: the axis alone reaches {y['robustness']['nominal_bw_hz']:.3f} Hz" in html
    # an axis without k_at or payload: no worst case, the page as before
    x = robust["X"]
    assert "worst" not in x["predicted"] and "Worst case" not in _axis_html(
        AxisPart(axis="X", kind="linear", tuned=x, rec=REC))


def test_the_dashboard_gives_the_worst_case_per_limit_with_its_case(robust):
    y = robust["Y"]
    lim = approval.machine_limits(VARIED, "Y")
    wc = approval.worst_case(y, lim)
    assert wc["cases"] == y["predicted"]["worst"]["cases"] == 6 and len(wc["labels"]) == 6
    rows = {r["constraint"]: r for r in wc["rows"]}
    assert set(rows) == {"vel_gm_db", "vel_pm_deg", "vel_peak_db", "pos_gm_db", "pos_pm_deg", "pos_peak_db"}
    gm = rows["pos_gm_db"]
    assert gm["nominal"] == pytest.approx(y["predicted"]["position"]["gm_db"])
    assert gm["worst"] == pytest.approx(y["predicted"]["worst"]["position"]["gm_db"]) and gm["worst"] <= gm["nominal"]
    # against the machine file's 15 dB, which is also the design's limit; the nominal plant was
    # designed to the tightened one
    assert gm["case"] == "x -300 mm, payload 250 kg" and gm["limit"] == 15.0 == y["limits"]["pos_gm_db"]
    assert y["tightened_limits"]["pos_gm_db"] > 15.0 and "tightened_limits" not in robust["X"]
    # the price of robustness: the axis alone, nominal against every case
    price = wc["price"]
    assert price == y["robustness"] and 0 < price["robust_bw_hz"] < price["nominal_bw_hz"]
    assert price["price_pct"] == pytest.approx(100 * (1 - price["robust_bw_hz"] / price["nominal_bw_hz"]), abs=1e-3)
    assert "robustness" not in robust["X"]
    assert all(r["ok"] for r in wc["rows"])                   # the robust design holds on every case
    assert all(r["ok"] is None for r in approval.worst_case(y)["rows"])   # no limits, no miss reported
    assert approval.worst_case(robust["X"]) is None and approval.spread(robust["Y"]) is None
    # the review before approval carries it
    rows_ = [{"rec_id": "r0", "seq": 1, "created_at": 0.0, "status": "pending", "bw_hz": None,
              "design": {"axes": list(robust.values())}, "payload": {"axes": []}}]
    (r,) = approval.recommendations(rows_, [], ["r0"], {}, live=True, limits={"Y": lim})
    by = {a["axis"]: a for a in r["axes"]}
    assert by["Y"]["worst"] == wc and by["X"]["worst"] is None and by["Y"]["spread"] is None


def test_a_schedule_s_points_in_the_report_and_the_review():
    """A scheduled design: the settings written at each support point, as designed, in the
    report's table and the dashboard's review (nothing for an unscheduled axis)."""
    from tests.agent.test_policy_schedule import ONLY_Y
    y = engine.tune_machine(ONLY_Y, verify=False, circle=False, structure="p-pi",
                            schedule=True).model_dump(mode="json")["axes"][0]
    sc = approval.schedule(y)
    pts = y["schedule"]["points"]
    assert [p["position_mm"] for p in sc["points"]] == [p["position_mm"] for p in pts] and len(pts) >= 3
    for p, q in zip(sc["points"], pts, strict=True):
        for k in ("kpp", "kvp", "kvi"):
            assert p["settings"][k] == pytest.approx(q["gains"][k])
            assert p["vs_after_pct"][k] == pytest.approx(100 * (q["gains"][k] / y["after"][k] - 1))
        assert p["bw_hz"] > 0 and p["worst_pos_gm_db"] >= 15.0 - 0.01 and p["missed"] == []
    html = _axis_html(AxisPart(axis="Y", kind="linear", tuned=y, rec=REC))
    assert "<h3>Scheduled settings</h3>" in html
    for p in sc["points"]:
        assert f"{p['position_mm']:.1f} mm" in html and f"{p['settings']['kpp']:.5g}" in html
    rows_ = [{"rec_id": "r0", "seq": 1, "created_at": 0.0, "status": "pending", "bw_hz": None,
              "design": {"axes": [y]}, "payload": {"axes": []}}]
    (r,) = approval.recommendations(rows_, [], ["r0"], {}, live=True)
    assert r["axes"][0]["schedule"] == sc
    unscheduled = engine.tune_machine(ONLY_Y, verify=False, circle=False, structure="p-pi")
    assert approval.schedule(unscheduled.model_dump(mode="json")["axes"][0]) is None

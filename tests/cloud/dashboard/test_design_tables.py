"""A robust, scheduled design with a run-to-run spread in a real browser (headless Chromium), over
the report's tuned history served by `machdr-cloud dashboard` (history only): on the axis page
and in the review before approval, the worst-case table with the price of robustness, the spread
table and the schedule with one row per support point, the design's own numbers, no error in
the page and nothing wider than a phone (390 px). Without a live agent nothing is approvable, so
the review is opened by the function its button calls (``Tuning.review``)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from machdr.cloud import design as designs
from machdr.cloud import engine, spread
from machdr.shared.gains import Gains
from tests.cloud.dashboard import dashsys
from tests.cloud.dashboard.dashcdp import CHROMIUM, Browser
from tests.cloud.dashboard.test_browser import LAYOUT, SIZES
from tests.cloud.report import rephistory
from tests.cloud.test_scheduled import VARIED
from tests.cloud.test_spread import _ident

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not CHROMIUM.exists(),
                                 reason="/usr/bin/chromium is not installed "
                                        "(apt-get install -y chromium)")]
M = "/api/machines/mcu5x"
TOKEN = "design-tables-token-0123456789"
MODES_HZ = [50.0, 50.1, 49.9, 50.2, 49.8]       # 0.8 % range: beyond the 0.5 % target


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """The tuned history, then a newer recommendation: mcu5x with Y ±30 % stiff along its travel
    and a 0-250 kg payload (robust, scheduled at its support points), Y repeated 5 times."""
    root = tmp_path_factory.mktemp("design-tables")
    h = rephistory.build(root)
    st = h["store"]
    d = engine.tune_machine(VARIED, verify=False, circle=False, schedule=True)
    y = next(a for a in d.axes if a.axis == "Y")
    ids = [_ident(f, 0.02 + 1e-5 * i, 0.3 + 0.1 * i) for i, f in enumerate(MODES_HZ)]
    gains = [Gains(**{**y.after.model_dump(), "kvi": y.after.kvi * (1 + 0.004 * i)}) for i in range(5)]
    d = spread.with_spread(d, {"Y": spread.spread_of("Y", ids, gains, position=0.0,
                                                     capture_ids=list("abcde"))})
    first = st.recommendations("mcu5x")[-1]
    rec = designs.recommendation(d, seq=2, reason="robust over Y's travel and payload")
    assert st.add_recommendation(rec.rec_id, "mcu5x", d.bw_hz(), rec.model_dump(mode="json"),
                                 "published", group=first["group"], model_ids=[rec.rec_id],
                                 design=d.model_dump(mode="json")) == 2
    try:
        with dashsys.serve_history(root, h["data_dir"], TOKEN) as s:
            yield {"sys": s, "y": y.model_dump(mode="json"), "rec_id": rec.rec_id, "root": root}
    finally:
        st.close()


def _cells(page, sel: str) -> list[list[str]]:
    return page.js(f"Array.from(document.querySelectorAll({sel!r})).map((r) => "
                   "Array.from(r.cells).map((c) => c.textContent))")


def _number(text: str) -> float:
    return float(re.match(r"[-+]?[\d.]+(e[-+]?\d+)?", text).group(0))


def _check_tables(page, scope: str, api_axis: dict, y: dict) -> None:
    """The three tables under ``scope`` (a CSS selector) against the API's axis entry (with
    worst, spread, schedule) and the stored design ``y``."""
    w, sp, sc = api_axis["worst"], api_axis["spread"], api_axis["schedule"]
    # worst case: one row per limited loop metric, the worst value and the case that gave it
    rows = _cells(page, scope + " table.worst tbody tr")
    assert [r["constraint"] for r in w["rows"]] == page.js(
        f"Array.from(document.querySelectorAll('{scope} table.worst tbody tr')).map((r) => r.dataset.constraint)")
    assert len(rows) == 6 and w["cases"] == y["predicted"]["worst"]["cases"] == 6
    gm = next(c for c, r in zip(rows, w["rows"], strict=True) if r["constraint"] == "pos_gm_db")
    worst_gm = y["predicted"]["worst"]["position"]["gm_db"]
    assert gm[2] == f"{y['predicted']['position']['gm_db']:.2f}" and gm[3] == f"{worst_gm:.2f}"
    assert gm[1] == "≥ 15 dB" and gm[4] == y["predicted"]["worst"]["case"]["position.gm_db"]
    assert all(c[5] == "✔ holds" for c in rows), rows
    head = page.js(f"document.querySelector('{scope} div.worst > .muted').textContent")
    assert head.startswith("worst case over 6 cases: ") and all(c["label"] in head for c in y["cases"])
    price = page.js(f"document.querySelector('{scope} .price').textContent")
    r = y["robustness"]
    assert (f"{r['nominal_bw_hz']:.3f} Hz alone on the nominal plant → {r['robust_bw_hz']:.3f} Hz "
            f"on every case (−{r['price_pct']:.1f} %)") in price and f"{r['group_bw_hz']:.3f} Hz" in price
    # spread: every quantity, the ones beyond their target flagged, the warnings shown
    rows = _cells(page, scope + " table.spread tbody tr")
    assert [c[0] for c in rows] == [q["words"] for q in sp["rows"]] and len(rows) >= 6
    for c, q in zip(rows, sp["rows"], strict=True):
        assert int(c[1]) == q["n"] == 5 and _number(c[2]) == pytest.approx(q["mean"], rel=1e-5)
        assert c[6].startswith("⚠ > " if q["exceeded"] else "✔ ≤ ") or q.get("target") is None
    mode = next(c for c, q in zip(rows, sp["rows"], strict=True) if q["quantity"] == "mode_hz")
    assert mode[5] == "0.800 %" and mode[6] == "⚠ > 0.5 %"
    warns = page.js(f"Array.from(document.querySelectorAll('{scope} .spread-warning')).map((x) => x.textContent)")
    assert len(warns) == len(sp["warnings"]) == 2 and "table mode spreads 0.8 %" in warns[0]
    # schedule: one row per support point, the settings the design writes there
    pts = y["schedule"]["points"]
    rows = _cells(page, scope + " table.schedule tbody tr")
    assert len(rows) == len(pts) == 3 and [c[0] for c in rows] == [f"{p['position_mm']:.1f} mm" for p in pts]
    heads = page.js(f"Array.from(document.querySelectorAll('{scope} table.schedule th')).map((x) => x.textContent)")
    for c, p, q in zip(rows, pts, sc["points"], strict=True):
        for i, k in enumerate(sc["settings"], start=1):
            assert _number(c[i]) == pytest.approx(p["gains"][k], rel=1e-4), (heads[i], c[i])
            assert "+0.0 %" not in c[i] and "-0.0 %" not in c[i], c[i]
        kpp = c[1 + sc["settings"].index("kpp")]
        pct = f"{100 * (p['gains']['kpp'] / y['after']['kpp'] - 1):+.1f}"
        assert kpp.endswith(f" ({'0.0' if float(pct) == 0 else pct} %)"), kpp   # no "+0.0 %"
        assert c[-3] == f"{q['bw_hz']:.3f} Hz" and c[-2] == f"{q['worst_pos_gm_db']:.2f} dB" and c[-1] == "✔ holds"
    assert sc["settings"][:3] == ["kpp", "kvp", "kvi"]


def test_worst_case_spread_and_schedule_in_the_browser(served, tmp_path):
    s, y = served["sys"], served["y"]
    t = s.api(M + "/tuning")
    by = {a["axis"]: a for a in t["axes"]}
    assert by["Y"]["recommended"]["rec_id"] == served["rec_id"]
    assert all(by[a]["recommended"]["worst"] is None for a in ("X", "Z", "A", "C"))
    shots = Path(os.environ.get("MACHDR_SCREENSHOTS") or served["root"] / "screenshots")
    shots.mkdir(parents=True, exist_ok=True)
    b = Browser(tmp_path / "profile", tmp_path / "chromium.log")
    try:
        p = b.page(*SIZES["1440"])
        p.goto(s.base + "/machines/mcu5x#tuning")
        p.wait("!!document.querySelector('#axis-Y table.schedule')", 15, "Y's schedule")
        p.wait("document.querySelectorAll('.plots[data-drawn]').length === 5", 60, "the plots")
        # the axis page: the tables under Y only
        _check_tables(p, "#axis-Y", by["Y"]["recommended"], y)
        assert p.js("document.querySelectorAll('table.worst, table.spread, table.schedule').length") == 3
        p.js("document.querySelector('#axis-Y div.worst').scrollIntoView()")
        p.screenshot(shots / "design-tables-axis-1440.png", full=False)
        # the review before approval, as its button opens it, for the newest recommendation
        (top,) = [r for r in t["recommendations"] if r["rec_id"] == served["rec_id"]]
        assert top["newest"] and not top["approvable"]
        p.js(f"Tuning.review(Tuning.doc.recommendations.find((r) => r.rec_id === {served['rec_id']!r}))")
        p.wait("!!document.querySelector('#confirm .confirm-axis[data-axis=\"Y\"] table.schedule')", 5, "the review")
        ya = next(a for a in top["axes"] if a["axis"] == "Y")
        _check_tables(p, '#confirm .confirm-axis[data-axis="Y"]', ya, y)
        assert p.js("document.querySelectorAll('#confirm table.worst, #confirm table.schedule').length") == 2
        p.js("document.querySelector('#confirm .confirm-axis[data-axis=\"Y\"] div.worst').scrollIntoView()")
        p.screenshot(shots / "design-tables-review-1440.png", full=False)
        # on a phone: nothing reaches past the viewport (the tables scroll inside their boxes)
        p.size(*SIZES["390"])
        p.goto(s.base + "/machines/mcu5x#tuning")
        p.wait("!!document.querySelector('#axis-Y table.schedule')", 15, "Y's schedule on a phone")
        p.wait("document.querySelectorAll('.plots[data-drawn]').length === 5", 60, "the plots on a phone")
        p.js(f"Tuning.review(Tuning.doc.recommendations.find((r) => r.rec_id === {served['rec_id']!r}))")
        got = p.js(LAYOUT)
        assert got["scroll"] <= got["width"] and not got["wide"], got
        p.js("document.querySelector('#axis-Y div.worst').scrollIntoView()")
        p.screenshot(shots / "design-tables-axis-390.png", full=False)
        p.js("document.querySelector('#confirm .confirm-axis[data-axis=\"Y\"] div.schedule').scrollIntoView()")
        p.screenshot(shots / "design-tables-review-390.png", full=False)
        assert p.errors() == []
        p.close()
    finally:
        b.close()

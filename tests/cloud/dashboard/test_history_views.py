"""The dashboard over a real tuned history, without a live agent (``machdr-cloud dashboard
--data-dir``, history only): the trends endpoint against the history it reads, the place of each
recommendation (newest, superseded, applied) and the API refusing a superseded one with 409
before anything is forwarded, and one verdict per axis with the agent's verification."""

from __future__ import annotations

import copy
import time
import uuid
from pathlib import Path

import pytest

from tests.cloud.dashboard import dashsys
from tests.cloud.report import rephistory

pytestmark = pytest.mark.slow
M = "/api/machines/mcu5x"
TOKEN = "history-view-token-0123456789"
VERIFIED = "measured matches prediction: X: max 0.42 dB; Y: max 1.10 dB; Z: max 0.30 dB; " \
           "A: max 0.20 dB; C: only 3 points with coherence >= 0.9"


def _newer(store, rec: dict, k: float) -> str:
    """A newer recommendation for the same group, computed from the applied gains (× k; the
    filters kept as they are)."""
    d = copy.deepcopy(rec["design"])
    for a in d["axes"]:
        a["before"] = dict(a["after"])
        a["after"] = {g: v * k if isinstance(v, float) else v for g, v in a["before"].items()}
    rid = uuid.uuid4().hex
    store.add_recommendation(rid, "mcu5x", rec["bw_hz"], {**rec["payload"], "rec_id": rid}, "pending",
                             group=rec["group"], model_ids=[rid], design=d)
    store.add_change({"change_id": uuid.uuid4().hex, "machine_id": "mcu5x", "rec_id": rid,
                      "action": "pending", "reason": "manual policy", "at": time.time()})
    return rid


@pytest.fixture(scope="module")
def hist(tmp_path_factory):
    """The report's tuned history (applied, X and C re-captured), the agent's verification of
    it, then two newer recommendations pending (the first superseded by the second); served."""
    root = tmp_path_factory.mktemp("history-views")
    h = rephistory.build(root)
    st = h["store"]
    first = st.recommendations("mcu5x")[-1]
    st.add_change({"change_id": uuid.uuid4().hex, "machine_id": "mcu5x", "rec_id": first["rec_id"],
                   "action": "verified", "reason": VERIFIED, "at": time.time()})
    second = _newer(st, first, 1.6)
    third = _newer(st, st.recommendations("mcu5x")[-1], 1.1)
    try:
        with dashsys.serve_history(root, h["data_dir"], TOKEN) as s:
            yield {"sys": s, "store": st, "ids": [first["rec_id"], second, third], "root": root}
    finally:
        st.close()


def test_trends_are_the_history_per_axis(hist):
    st, t = hist["store"], hist["sys"].api(M + "/trends")
    assert set(t["axes"]) == {"X", "Y", "Z", "A", "C"}
    for axis, pts in t["axes"].items():
        assert [p["at"] for p in pts] == sorted(p["at"] for p in pts)
        models = [p for p in pts if p["kind"] == "model"]
        stored = st.models("mcu5x", axis)
        assert [p["model_id"] for p in models] == [m["model_id"] for m in stored]
        for p, m in zip(models, stored, strict=True):
            params, se = m["model"]["params"], m["model"]["stderr"]
            for k, v in params.items():
                assert p["values"][k] == pytest.approx(v) and p["stderr"][k] == pytest.approx(se[k])
            assert p["utc"].endswith("Z") and p["values"]["fit_error"] == pytest.approx(m["model"]["fit_error"])
        recs = [p for p in pts if p["kind"] == "recommendation"]
        assert [p["rec_id"] for p in recs] == hist["ids"]
        for p, r in zip(recs, st.recommendations("mcu5x"), strict=True):
            a = next(x for x in r["design"]["axes"] if x["axis"] == axis)
            for k, v in a["after"].items():
                if k != "filters":              # the trends carry the numbers, not the filters
                    assert p["values"][k] == pytest.approx(v)
            assert p["values"]["vel_gm_db"] == pytest.approx(a["predicted"]["velocity"]["gm_db"])
            assert p["values"]["pos_bw_hz"] == pytest.approx(a["predicted"]["position"]["bw_hz"])
        applied = [p for p in pts if p["kind"] == "applied"]
        ch = [c for c in st.changes("mcu5x") if c["action"] == "applied" and c["axis"] == axis]
        assert [p["at"] for p in applied] == [c["at"] for c in ch] and len(ch) == 1
        ver = [p for p in pts if p["kind"] == "verification"]
        assert len(ver) == 1 and ver[0]["rec_id"] == hist["ids"][0]
    assert t["axes"]["X"][-1]["kind"] == "recommendation"
    assert [p["values"]["max_error_db"] for p in t["axes"]["Y"] if p["kind"] == "verification"] == [1.10]


def test_places_of_recommendations_and_a_superseded_one_refused_before_forwarding(hist):
    s, (first, second, third) = hist["sys"], hist["ids"]
    t = s.api(M + "/tuning")
    recs = t["recommendations"]
    assert [r["rec_id"] for r in recs] == [third, second, first]
    assert [r["seq"] for r in recs] == [3, 2, 1]
    assert recs[0]["newest"] and recs[0]["state"] == "newest"
    assert recs[1]["state"] == "superseded" and "superseded by seq 3" in recs[1]["not_approvable"]
    assert recs[2]["status"] == "applied" and "applied already" in recs[2]["not_approvable"]
    # history only: nothing is pending on a live agent, so nothing is approvable
    assert not any(r["approvable"] for r in recs) and not t["live"]
    for a in recs[0]["axes"]:
        pct = {c["setting"]: round(c["change_pct"], 6) for c in a["changes"] if c["change_pct"] is not None}
        assert pct.keys() >= {"kpp", "kvp", "kvi"} and set(pct.values()) == {10.0}, pct
        # settings off before and after, and the same filters: no % and nothing large
        assert all(c["before"] == 0 or c["setting"] == "filters" for c in a["changes"] if c["change_pct"] is None)
        assert not any(c["large"] for c in a["changes"])
    assert all(c["large"] and round(c["change_pct"]) == 60 for a in recs[1]["axes"] for c in a["changes"]
               if c["change_pct"] is not None)
    # the API refuses the superseded and the applied one itself (409, recorded, not forwarded:
    # without Zenoh a forwarded request would be a 503)
    for rid, why in ((second, "superseded by seq 3"), (first, "applied already")):
        r = s.post(M + "/approve", {"rec_id": rid, "who": "tester"}, token=TOKEN)
        assert r.status == 409 and why in r.json()["detail"], r
    assert s.post(M + "/approve", {"rec_id": third}, token=TOKEN).status == 503
    log = s.api(M + "/requests")
    assert [x["outcome"] for x in log] == ["refused", "refused", "unreachable"]


def test_one_verdict_per_axis_with_the_verification(hist):
    t = hist["sys"].api(M + "/tuning")
    v = {x["axis"]: x for x in t["verdicts"]}
    assert list(v) == ["X", "Y", "Z", "A", "C"]
    assert "within 0.42 dB" in v["X"]["text"] and "within 1.10 dB" in v["Y"]["text"]
    assert "only 3 points" in v["C"]["text"]
    for x in v.values():
        assert x["state"] == "waiting for approval" and "running seq 1 (applied" in x["text"]
        assert ("limited by the" in x["text"]) == bool(x["binding"])


def test_history_only_in_the_browser_offline_not_alive_dark_and_narrow(hist, tmp_path):
    """Without a live view: the fleet does not show the machine alive, monitoring says offline
    (not "waiting" for ever), nothing is approvable; in dark mode and on a phone."""
    from tests.cloud.dashboard.dashcdp import CHROMIUM, Browser
    from tests.cloud.dashboard.test_browser import LAYOUT, SIZES
    if not CHROMIUM.exists():
        pytest.skip("/usr/bin/chromium is not installed (apt-get install -y chromium)")
    s = hist["sys"]
    (m,) = [x for x in s.api("/api/machines") if x["machine_id"] == "mcu5x"]
    assert not m["alive"] and m["alive_source"] == "history"
    assert m["attention"][0]["level"] == "bad" and "no live view" in m["attention"][0]["text"]
    base = f"http://127.0.0.1:{s.port}"
    import os
    shots = Path(os.environ.get("MACHDR_SCREENSHOTS") or hist["root"] / "screenshots")
    shots.mkdir(parents=True, exist_ok=True)
    b = Browser(tmp_path / "profile", tmp_path / "chromium.log")
    try:
        p = b.page(*SIZES["390"])
        p.send("Emulation.setEmulatedMedia", {"features": [{"name": "prefers-color-scheme", "value": "dark"}]})
        p.goto(base + "/")
        p.wait("window.__machdr.ready", 15, "the fleet")
        cell = p.js("document.querySelector('tr[data-machine=\"mcu5x\"] td.alive').textContent")
        assert "alive" not in cell.replace("not live", "") and "not live" in cell
        assert p.js("document.querySelector('tr[data-machine=\"mcu5x\"]').classList.contains('stale')")
        bg = p.js("getComputedStyle(document.body).backgroundColor")
        assert sum(int(x) for x in bg[bg.index("(") + 1:-1].split(",")[:3]) < 150, bg   # dark
        got = p.js(LAYOUT)
        assert got["scroll"] <= got["width"] and not got["wide"], got
        p.screenshot(shots / "history-only-fleet-dark-390.png", full=False)
        p.goto(base + "/machines/mcu5x#monitoring")
        p.wait("document.getElementById('rate').textContent.startsWith('offline')", 15, "offline")
        states = p.js("Array.from(document.querySelectorAll('.strip .state')).map((x) => x.textContent)")
        assert states == ["offline"] * 5, states
        assert p.js("document.getElementById('cap-go').disabled")
        p.goto(base + "/machines/mcu5x#tuning")
        p.wait("document.querySelectorAll('#recs tbody tr').length === 3", 15, "the recommendations")
        assert p.js("document.querySelectorAll('button.approve').length") == 0
        why = p.js("Array.from(document.querySelectorAll('.not-approvable')).map((x) => x.textContent)")
        assert any("superseded by seq 3" in w for w in why) and any("applied already" in w for w in why)
        got = p.js(LAYOUT)
        assert got["scroll"] <= got["width"] and not got["wide"], got
        p.screenshot(shots / "history-only-tuning-dark-390.png", full=False)
        p.close()
    finally:
        b.close()


def test_the_approval_rule_on_the_history_rows(hist):
    """What the API refuses, on the stored rows: the newest pending is approvable when the agent
    has it pending at its before gains; stale at other gains; refused once the agent refused it."""
    from machdr.cloud.dashboard import approval
    st, (_, second, third) = hist["store"], hist["ids"]
    rows, changes = st.recommendations("mcu5x"), st.changes("mcu5x")
    before = {a["axis"]: a["before"] for a in rows[-1]["design"]["axes"]}
    top = approval.recommendations(rows, changes, [second, third], before, live=True)[0]
    assert top["rec_id"] == third and top["approvable"] and not top["stale_axes"]
    assert approval.refusal(rows, changes, third, [third], before) is None
    moved = {**before, "X": {k: 1.01 * v for k, v in before["X"].items()}}
    top = approval.recommendations(rows, changes, [third], moved, live=True)[0]
    assert top["stale_axes"] == ["X"] and "other gains than X" in top["not_approvable"]
    assert "other gains" in approval.refusal(rows, changes, third, [third], moved)
    refused = rows[:-1] + [{**rows[-1], "status": "refused"}]
    top = approval.recommendations(refused, changes, [third], before, live=True)[0]
    assert not top["approvable"] and "was refused already" in top["not_approvable"]
    assert "refused already" in approval.refusal(refused, changes, third, [third], before)
    assert approval.refusal(rows, changes, "not-in-the-history", [], before) is None   # the agent answers

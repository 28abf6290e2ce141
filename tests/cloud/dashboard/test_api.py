"""The JSON API against the running system: what each endpoint returns, and bad input refused
with a clear 4xx before anything is forwarded or recorded."""

from __future__ import annotations

import hashlib

import pytest

from machdr.shared.gains import Gains
from tests.cloud.dashboard.dashsys import MAX_BODY, TOKEN

pytestmark = pytest.mark.slow

M = "/api/machines/mcu5x"
AXES = ["X", "Y", "Z", "A", "C"]


def test_openapi_documents_every_endpoint(dash):
    spec = dash.api("/api/openapi.json")
    paths = spec["paths"]
    for p in ("/api/machines", "/api/machines/{mid}", "/api/machines/{mid}/tuning",
              "/api/machines/{mid}/history", "/api/machines/{mid}/captures",
              "/api/machines/{mid}/captures/{capture_id}.mcap", "/api/machines/{mid}/figures/{name}",
              "/api/machines/{mid}/approve", "/api/machines/{mid}/capture", "/api/events"):
        assert p in paths, p
    assert "post" in paths["/api/machines/{mid}/approve"]
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    page = dash.get("/api")
    assert page.status == 200 and b"apidoc.js" in page.body
    assert dash.get("/docs").status == 404   # FastAPI's docs page would load a CDN


def test_pages_fetch_nothing_from_elsewhere(dash):
    for path in ("/", "/machines/mcu5x", "/api"):
        r = dash.get(path)
        assert r.status == 200
        assert "default-src 'self'" in r.headers["content-security-policy"]
        assert b"http://" not in r.body and b"https://" not in r.body
    for name in ("common.js", "fleet.js", "tuning.js", "monitor.js", "history.js", "machine.js",
                 "plots.js", "trends.js", "style.css", "vendor/uPlot.min.css"):
        r = dash.get(f"/static/{name}")
        assert r.status == 200 and b"https://" not in r.body and b"http://" not in r.body, name
    # the vendored plotting library: its only address is its banner comment; its licence is served
    r = dash.get("/static/vendor/uPlot.iife.min.js")
    assert r.status == 200 and r.body.startswith(b"/*! https://github.com/leeoniya/uPlot (v1.6.32) */")
    assert r.body.count(b"https://") == 1 and b"http://" not in r.body
    assert b"MIT License" in dash.get("/static/vendor/uPlot.LICENSE").body


def test_fleet_lists_the_machine_with_its_pending_recommendation(dash, pending):
    (m,) = [x for x in dash.api("/api/machines") if x["machine_id"] == "mcu5x"]
    assert m["alive"] and m["alive_source"] == "live" and m["policy"] == "manual"
    assert sorted(m["pending"]) == sorted(dash.pending())
    assert m["last_capture"]["axis"] in AXES
    assert m["last_recommendation"]["rec_id"] == pending and pending in m["pending"]
    assert m["last_recommendation"]["status"] == "pending" and not m["last_recommendation"]["applied"]
    assert set(m["axes"]) == set(AXES)


def test_tuning_has_every_axis_with_model_gains_and_figures(dash, pending):
    t = dash.api(M + "/tuning")
    assert sorted(t["pending"]) == sorted(dash.pending())
    assert [a["axis"] for a in t["axes"]] == AXES
    current = dash.gains()
    for a in t["axes"]:
        assert a["model"] is not None and a["model"]["params"]
        assert all(p["value"] is not None for p in a["model"]["params"])
        assert any(p["stderr"] is not None for p in a["model"]["params"])
        rec = a["recommended"]
        assert rec["rec_id"] == pending and pending in t["pending"] and rec["status"] == "pending"
        assert set(rec["after"]) >= {"kpp", "kvp", "kvi", "vel_ff"}
        assert rec["predicted"]["position"]["bw_hz"] > 0
        assert rec["predicted_before"]["velocity"]["pm_deg"] is not None
        assert isinstance(rec["binding"], list) and isinstance(rec["infeasible"], list)
        assert a["current_source"] == "agent"
        assert Gains.model_validate(a["current"]).same(Gains.model_validate(current[a["axis"]]))
        assert [f["name"] for f in a["figures"]] == [f"bode_{a['axis']}.png",
                                                     f"position_loop_{a['axis']}.png"]
    assert {c["plane"] for c in t["circle"]} == {"XY", "XZ", "YZ"}
    for url in (t["axes"][0]["figures"][0]["url"], t["axes"][3]["figures"][1]["url"],
                t["circle"][0]["figure"]["url"]):
        r = dash.get(url)
        assert r.status == 200 and r.headers["content-type"] == "image/png", url
        assert r.body.startswith(b"\x89PNG\r\n\x1a\n") and len(r.body) > 10_000


def test_history_in_time_order_filtered_and_captures_download(dash):
    ev = dash.api(M + "/history")
    assert [e["at"] for e in ev] == sorted(e["at"] for e in ev)
    kinds = {e["kind"] for e in ev}
    assert {"capture", "model", "recommendation", "pending", "request"} <= kinds
    x = dash.api(M + "/history?axis=X")
    assert x and all("X" in e["axes"] for e in x)
    assert {e["axis"] for e in x if e["kind"] in ("capture", "model")} == {"X"}
    assert any(e["kind"] == "recommendation" for e in x)   # it covers X
    caps = dash.api(M + "/history?kind=capture")
    assert {e["kind"] for e in caps} == {"capture"} and len(caps) >= 5
    assert len(dash.api(M + "/history?kind=capture&limit=2")) == 2
    listed = {c["capture_id"]: c for c in dash.api(M + "/captures?axis=Y")}
    assert listed and {c["axis"] for c in listed.values()} == {"Y"}
    cid, c = next(iter(listed.items()))
    r = dash.get(c["download"])
    assert r.status == 200 and r.body.startswith(b"\x89MCAP0\r\n")
    assert hashlib.sha256(r.body).hexdigest() == c["sha256"]
    assert f'{cid}.mcap' in r.headers["content-disposition"]


def test_history_lists_each_capture_once_and_every_mcap_link_resolves(dash):
    """The agent reports each capture it takes (audit action "capture"); that report is not a
    second capture row, whose MCAP link (a change id) answered 404."""
    import json
    import subprocess

    from tests.cloud.dashboard.dashsys import BIN
    stored = {c["capture_id"] for c in dash.api(M + "/captures")}
    assert len(stored) >= 5
    ev = dash.api(M + "/history")
    ids = [e["id"] for e in ev if e["kind"] == "capture"]
    assert sorted(ids) == sorted(stored), ids          # each once, and only captures
    links = [e["download"] for e in ev if e.get("download")]
    assert len(links) == len(stored)
    for url in links:
        r = dash.get(url)
        assert r.status == 200 and r.body.startswith(b"\x89MCAP0\r\n"), (url, r)
        assert r.headers["access-control-allow-origin"] == "https://app.foxglove.dev"
    # "open in Foxglove": the link hands Foxglove's web app the file's URL; its preflight passes
    fox = next(e["foxglove"] for e in ev if e.get("download"))
    assert fox.startswith("https://app.foxglove.dev/") and fox.endswith("ds.url=")
    r = dash.request("OPTIONS", links[0], headers={"Origin": "https://app.foxglove.dev",
                                                   "Access-Control-Request-Method": "GET"})
    assert r.status == 204 and r.headers["access-control-allow-private-network"] == "true"
    r = subprocess.run([str(BIN / "machdr-cloud"), "history", "mcu5x", "--data-dir", str(dash.data),
                        "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    cli = [e["id"] for e in json.loads(r.stdout) if e["kind"] == "capture"]
    assert sorted(cli) == sorted(stored), cli


def _state(dash) -> dict:
    """What a bad request must not change: the agent's audit, gains and pending list, the
    cloud's history (with the dashboard's request log)."""
    return {"audit": [e.change_id for e in dash.audit()], "gains": dash.gains(),
            "pending": dash.pending(), "history": [e["id"] for e in dash.api(M + "/history")],
            "requests": [r["request_id"] for r in dash.api(M + "/requests")]}


BIG = b'{"rec_id": "' + b"a" * (MAX_BODY + 100) + b'"}'

# (method, path, body, token, extra, expected status)
BAD = [
    ("GET", "/api/machines/nope", None, None, {}, 404),
    ("GET", "/api/machines/nope/tuning", None, None, {}, 404),
    ("GET", "/api/machines/nope/history", None, None, {}, 404),
    ("GET", "/api/machines/nope/captures", None, None, {}, 404),
    ("GET", "/api/machines/bad%20id/tuning", None, None, {}, 422),
    ("GET", M + "/figures/bode_W.png", None, None, {}, 404),
    ("GET", M + "/figures/..%2Fhistory.db", None, None, {}, 404),
    ("GET", M + "/figures/bode_X.svg", None, None, {}, 422),
    ("GET", M + "/captures/nope-0000.mcap", None, None, {}, 404),
    ("GET", M + "/history?axis=1", None, None, {}, 422),
    ("GET", M + "/history?limit=abc", None, None, {}, 422),
    ("GET", M + "/history?limit=0", None, None, {}, 422),
    ("GET", M + "/history?kind=bogus", None, None, {}, 422),
    ("GET", M + "/history?axsi=X", None, None, {}, 422),
    ("GET", "/api/events?monitor=perhaps", None, None, {}, 422),
    ("POST", M + "/approve", "PENDING", None, {}, 401),
    ("POST", M + "/approve", "PENDING", "wrong-token-wrong-token", {}, 403),
    ("POST", M + "/approve", "PENDING", None, {"Authorization": f"Basic {TOKEN}"}, 401),
    ("POST", M + "/capture", {"axis": "X"}, None, {}, 401),
    ("POST", M + "/capture", {"axis": "X"}, "x" * 16, {}, 403),
    ("POST", "/api/machines/nope/approve", "PENDING", TOKEN, {}, 404),
    ("POST", "/api/machines/nope/capture", {"axis": "X"}, TOKEN, {}, 404),
    ("POST", M + "/approve", b"{not json", TOKEN, {"Content-Type": "application/json"}, 422),
    ("POST", M + "/approve", {}, TOKEN, {}, 422),
    ("POST", M + "/approve", {"rec_id": "a/b"}, TOKEN, {}, 422),
    ("POST", M + "/approve", {"rec_id": "PENDING", "force": True}, TOKEN, {}, 422),
    ("POST", M + "/approve", {"rec_id": "PENDING", "who": "x" * 65}, TOKEN, {}, 422),
    ("POST", M + "/capture", {"axis": "W"}, TOKEN, {}, 422),
    ("POST", M + "/capture", {"axis": "X", "duration_s": -1}, TOKEN, {}, 422),
    ("POST", M + "/capture", {"axis": "X", "loop": "torque"}, TOKEN, {}, 422),
    ("POST", M + "/approve", BIG, TOKEN, {"Content-Type": "application/json"}, 413),
    ("POST", M + "/approve", BIG, None, {"Content-Type": "application/json"}, 413),
    ("POST", M + "/approve", BIG, TOKEN, {"Content-Type": "application/json", "chunked": True}, 413),
]


def test_bad_input_is_refused_and_changes_nothing(dash, pending):
    """Among them approvals of the pending recommendation without a valid token or body."""
    before = _state(dash)
    got = []
    for method, path, body, token, extra, want in BAD:
        extra = dict(extra)
        chunked = extra.pop("chunked", False)
        if body == "PENDING":
            body = {"rec_id": pending}
        elif isinstance(body, dict) and body.get("rec_id") == "PENDING":
            body = {**body, "rec_id": pending}
        r = dash.request(method, path, body, headers=extra, token=token, chunked=chunked)
        got.append((method, path, r.status, want))
        assert r.status == want, (method, path, extra, r)
        detail = r.json()["detail"]
        assert detail, (path, r)     # a reason, not an empty error
        if want == 401:
            assert r.headers.get("www-authenticate") == "Bearer"
    assert _state(dash) == before


def test_a_refusal_by_the_agent_is_a_409_with_its_reason_and_recorded(dash):
    before = _state(dash)
    r = dash.post(M + "/approve", {"rec_id": "no-such-rec", "who": "tester"}, token=TOKEN)
    assert r.status == 409, r
    out = r.json()
    assert not out["ok"] and out["outcome"] == "refused"
    assert "no pending recommendation" in out["detail"]
    assert out["request"]["who"] == "dashboard:tester"
    after = _state(dash)
    assert after["gains"] == before["gains"] and after["pending"] == before["pending"]
    assert after["audit"] == before["audit"]
    assert after["requests"] == before["requests"] + [out["request"]["request_id"]]
    ev = [e for e in dash.api(M + "/history?kind=request") if e["id"] == out["request"]["request_id"]]
    assert ev and "no pending recommendation" in ev[0]["detail"]["reason"]


def test_a_superseded_recommendation_is_refused_409_not_forwarded_and_recorded(dash):
    """Two pending: the older one, superseded, is neither approvable in the tuning document nor
    forwarded by the API; the newer is marked newest and is approvable, with its changes."""
    old, new = dash.supersede()
    t = dash.api(M + "/tuning")
    recs = {r["rec_id"]: r for r in t["recommendations"]}
    seqs = [r["seq"] for r in t["recommendations"]]
    assert seqs == sorted(seqs, reverse=True) and t["recommendations"][0]["rec_id"] == new
    assert recs[old]["state"] == "superseded" and not recs[old]["approvable"]
    assert "superseded by seq" in recs[old]["not_approvable"]
    assert recs[new]["newest"] and recs[new]["approvable"] and recs[new]["pending_on_agent"]
    assert recs[new]["created_utc"].endswith("Z")
    for a in recs[new]["axes"]:
        assert {c["setting"] for c in a["changes"]} >= {"kpp", "kvp", "kvi"}
        for c in a["changes"]:
            if c["setting"] == "filters" or not c["before"]:    # a count, or a setting switched on
                assert c["change_pct"] is None and c["large"] == (c["before"] != c["after"]), c
                continue
            assert c["change_pct"] == pytest.approx(100 * (c["after"] - c["before"]) / abs(c["before"]))
        assert {m["constraint"] for m in a["margins"]} >= {"vel_gm_db", "pos_pm_deg"}
    assert {v["axis"] for v in t["verdicts"]} == set(AXES)
    before = _state(dash)
    r = dash.post(M + "/approve", {"rec_id": old, "who": "tester"}, token=TOKEN)
    assert r.status == 409, r
    assert "superseded by seq" in r.json()["detail"] and r.json()["outcome"] == "refused"
    after = _state(dash)
    assert {k: after[k] for k in ("audit", "gains", "pending")} == \
        {k: before[k] for k in ("audit", "gains", "pending")}
    assert after["requests"] == before["requests"] + [r.json()["request"]["request_id"]]


def test_events_stream_is_live_from_zenoh(dash):
    import http.client
    import time
    conn = http.client.HTTPConnection("127.0.0.1", dash.port, timeout=10)
    conn.request("GET", "/api/events?machine=mcu5x&monitor=true")
    r = conn.getresponse()
    assert r.status == 200 and r.getheader("content-type").startswith("text/event-stream")
    events, t0 = [], time.monotonic()
    while time.monotonic() - t0 < 2.0:
        line = r.fp.readline().decode()
        if line.startswith("event: "):
            events.append(line[7:].strip())
    conn.close()
    assert events[0] == "hello"
    n = events.count("monitor")
    assert n >= 20, f"{n} monitoring blocks in 2 s (want >= 10/s)"
    assert "status" in events

"""The dashboard as a person uses it, in Debian's headless Chromium driven over the DevTools
protocol, at 1440×900 and 390×844 (a phone: nothing may overflow sideways): the fleet sorted by
what needs attention, the tuning view with one verdict per axis, its gains and its interactive
plots (redrawn after a new capture), the review that must be confirmed before an approval, a
superseded recommendation not approvable, live monitoring strips per axis, the history grouped
per recommendation and the trends. Screenshots of each view are kept (named at the end)."""

from __future__ import annotations

import json
import threading
import time

import pytest

from machdr.shared.gains import Gains
from tests.cloud.dashboard.dashcdp import CHROMIUM, Browser
from tests.cloud.dashboard.dashsys import TOKEN, wait_for

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not CHROMIUM.exists(),
                                 reason="/usr/bin/chromium is not installed "
                                        "(apt-get install -y chromium)")]
AXES = ["X", "Y", "Z", "A", "C"]
SIZES = {"1440": (1440, 900), "390": (390, 844)}
# layout facts of the page now: its width against the viewport's, and anything reaching past it
# (a wide table scrolls inside its own box: its rows may, the table may not)
LAYOUT = """(() => { const w = document.documentElement.clientWidth;
    const wide = Array.from(document.querySelectorAll('body *')).filter((e) => {
        const r = e.getBoundingClientRect(); return r.width > 0 && r.right > w + 1 &&
            !(e.parentElement && e.parentElement.closest('.scroll, table')); })
      .slice(0, 5).map((e) => e.tagName + '.' + e.className + '#' + e.id);
    return {scroll: document.documentElement.scrollWidth, width: w, wide}; })()"""


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    d = tmp_path_factory.mktemp("chromium")
    b = Browser(d / "profile", d / "chromium.log")
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def page(browser):
    p = browser.page(*SIZES["1440"])
    yield p
    p.close()


def no_overflow(page, settle_s: float = 3.0) -> None:
    """Nothing reaches past the viewport (after a resize the plots follow within ``settle_s``)."""
    end = time.monotonic() + settle_s
    while True:
        got = page.js(LAYOUT)
        if (got["scroll"] <= got["width"] and not got["wide"]) or time.monotonic() > end:
            break
        time.sleep(0.2)
    assert got["scroll"] <= got["width"] and not got["wide"], got


def test_fleet_sorted_by_attention_utc_and_fits_a_phone(dash, pending, page, shots):
    for size in SIZES:
        p = page
        p.size(*SIZES[size])
        p.goto(dash.base + "/")
        p.wait("window.__machdr.ready", 15, "the fleet table")
        p.wait("window.__machdr.events.hello >= 1", 10, "the live stream")
        row = p.js("""(() => { const r = document.querySelector('tr[data-machine="mcu5x"]');
            return r && {alive: r.querySelector('td.alive').textContent, score: Number(r.dataset.score),
                         link: r.querySelector('a').getAttribute('href'), text: r.textContent,
                         stale: r.classList.contains('stale')}; })()""")
        assert row and row["link"] == "/machines/mcu5x" and "✔ alive" in row["alive"] and not row["stale"]
        assert "waiting for approval" in row["alive"] and row["score"] >= 10      # icon + text
        assert "Z" in p.js("document.getElementById('summary').textContent")        # UTC
        assert p.js("document.getElementById('live').className") == "dot on"
        no_overflow(p)
        p.screenshot(shots / f"fleet-{size}.png", full=False)


def test_tuning_verdicts_gains_and_interactive_plots_at_both_sizes(dash, pending, page, shots):
    api = dash.api("/api/machines/mcu5x/tuning")
    page.goto(dash.base + "/machines/mcu5x#tuning")
    page.wait("window.__machdr.tuning", 15, "the tuning view")
    verdicts = page.js("Array.from(document.querySelectorAll('#verdicts li')).map((l) => "
                       "[l.dataset.axis, l.textContent, l.querySelector('.icon').textContent])")
    assert [v[0] for v in verdicts] == AXES and all(v[2] in "✔⚠✖ℹ" for v in verdicts)
    for (_, text, _), v in zip(verdicts, api["verdicts"], strict=True):
        assert v["text"] in text and "waiting for approval" in text
    shown = page.js("""Array.from(document.querySelectorAll('.axis[id^="axis-"]')).map((box) => {
        const cells = (sel) => Array.from(box.querySelectorAll(sel + ' td')).map((t) => t.textContent);
        return {axis: box.id.slice(5), after: cells('table.gains tr.after'),
                current: cells('table.gains tr.current'), params: box.querySelectorAll('table.params tr').length,
                binding: (box.querySelector('.binding') || {}).textContent,
                tracking: cells('table.tracking tr.after')}; })""")
    assert [s["axis"] for s in shown] == AXES
    for s, a in zip(shown, api["axes"], strict=True):
        after = a["recommended"]["after"]
        assert s["after"][0] == "recommended"
        for cell, k in zip(s["after"][1:4], ("kpp", "kvp", "kvi"), strict=True):
            assert float(cell) == pytest.approx(after[k], rel=1e-4), (s["axis"], k)
        for cell, k in zip(s["current"][1:4], ("kpp", "kvp", "kvi"), strict=True):
            assert float(cell) == pytest.approx(a["current"][k], rel=1e-4), (s["axis"], k)
        assert s["params"] > 5
        assert s["binding"] == ("; ".join(a["recommended"]["binding_words"]) or "no constraint binds")
        tr = a["recommended"]["predicted"]["tracking"]   # the predicted tracking, as the API has it
        assert float(s["tracking"][3]) == pytest.approx(tr["circle_radial_um"], abs=0.051), s["axis"]
        assert float(s["tracking"][4]) == pytest.approx(tr["following_um"], abs=0.51), s["axis"]
    # the plots: drawn in the page from JSON (uPlot), per axis the Bode of each loop with its
    # phase, both open loops and the closed position loop; the circle tests as polar plots
    plots = page.wait("""(() => { const p = Array.from(document.querySelectorAll('.plots[data-axis]'));
        return p.length === 5 && p.every((x) => x.dataset.drawn) && p.map((x) => ({axis: x.dataset.axis,
            names: Array.from(x.querySelectorAll('.plot[data-plot]')).map((c) => c.dataset.plot),
            canvases: x.querySelectorAll('.uplot canvas').length})); })()""", 60, "every axis's plots")
    for p in plots:
        assert {"bode-velocity", "bode-position", "phase-velocity", "open-velocity", "open-position",
                "closed-position"} <= set(p["names"]), p
        assert p["canvases"] >= len(p["names"]), p
    ink = page.wait(f"""(() => {{ const c = Array.from(document.querySelectorAll('canvas.polar'));
        return c.length === {len(api["circle"])} && c.map((cv) => {{ const d = cv.getContext('2d')
            .getImageData(0, 0, cv.width, cv.height).data; let n = 0;
            for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) n++; return n; }}); }})()""",
                    30, "the circle plots")
    assert all(n > 2000 for n in ink), ink
    # hover: the legend shows the values under the cursor
    box = page.js("""(() => {
        const e = document.querySelector('.plots[data-axis="X"] [data-plot="bode-velocity"] .u-over');
        e.scrollIntoView({block: 'center'}); const o = e.getBoundingClientRect();
        return {x: o.x + o.width / 2, y: o.y + o.height / 2}; })()""")
    page.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": box["x"], "y": box["y"]})
    legend = page.wait("""(() => { const v = Array.from(document.querySelectorAll(
        '.plots[data-axis="X"] [data-plot="bode-velocity"] .u-legend .u-value')).map((x) => x.textContent);
        return v.length && v[0] !== '–' && v; })()""", 5, "hover values in the legend")
    assert float(legend[0]) > 0                                    # the frequency under the cursor
    assert legend[1] != "–" and legend[2] != "–", legend           # measured and model, same f
    # zoom: a drag across the plot narrows its frequency range
    span = """(() => { const u = Plot.made.find((x) => x.root.closest(
        '.plots[data-axis="X"] [data-plot="bode-velocity"]')); return [u.scales.x.min, u.scales.x.max]; })()"""
    f0 = page.js(span)
    mouse = [("mousePressed", -80), ("mouseMoved", -20), ("mouseMoved", 40), ("mouseReleased", 40)]
    for kind, dx in mouse:
        page.send("Input.dispatchMouseEvent", {"type": kind, "x": box["x"] + dx, "y": box["y"],
                                               "button": "left", "buttons": 1, "clickCount": 1})
    f1 = page.wait(f"(() => {{ const s = {span}; return s[0] > {f0[0]} && s[1] < {f0[1]} && s; }})()", 5,
                   "the plot zoomed in")
    assert f0[0] < f1[0] < f1[1] < f0[1]
    png = next(iter(page.js("Array.from(document.querySelectorAll('a[data-figure]')).map((a) => a.href)")))
    r = dash.get(png.split(str(dash.port), 1)[1])
    assert r.status == 200 and r.body.startswith(b"\x89PNG")
    assert page.js("document.querySelectorAll('button.approve').length") == 1
    page.screenshot(shots / "tuning-1440.png", full=False)
    page.screenshot(shots / "tuning-full-1440.png")
    page.size(*SIZES["390"])
    page.goto(dash.base + "/machines/mcu5x#tuning")
    page.wait("document.querySelectorAll('.plots[data-drawn]').length === 5", 60, "the plots on a phone")
    widths = page.js("Array.from(document.querySelectorAll('.uplot')).map((u) => u.getBoundingClientRect().right)")
    assert widths and max(widths) <= 390, max(widths)
    no_overflow(page)
    page.screenshot(shots / "tuning-390.png", full=False)


def test_approve_needs_review_and_confirmation_refuses_superseded_then_applies(dash, page, shots):
    """Two pending: the superseded one has no button; the newest's button opens the review (no
    request sent yet); confirming without the token, with a wrong one, then with the right one.
    Approving uses up the pending recommendation: later tests that need one get a new one."""
    page.goto(dash.base + "/machines/mcu5x#tuning")
    src0 = page.wait("(document.querySelector('.plots[data-axis=\"X\"][data-drawn]') || {dataset: {}}).dataset.src",
                     60, "X's plots")
    old, rec_id = dash.supersede()     # X captured again: a new model, a newer recommendation
    # the open page redraws X's plots from the new capture by itself (live events)
    src1 = page.wait(f"""(() => {{ const p = document.querySelector('.plots[data-axis="X"][data-drawn]');
        return p && p.dataset.src !== {json.dumps(src0)} && p.dataset.src; }})()""", 60, "X's plots redrawn")
    assert "v=" in src1
    wait_for(lambda: page.js("(document.querySelector('.plots[data-axis=\"X\"][data-drawn]') || {dataset: {}})"
                             ".dataset.src") == dash.api("/api/machines/mcu5x/tuning")["axes"][0]["plots"],
             30, "X's plots of the newest model and recommendation")
    before, requests = dash.gains(), len(dash.api("/api/machines/mcu5x/requests"))
    page.wait(f"!!document.querySelector('button.approve[data-rec=\"{rec_id}\"]')", 15, "the approve button")
    rows = page.js("""Array.from(document.querySelectorAll('#recs tbody tr')).map((r) => ({rec: r.dataset.rec,
        state: r.dataset.state, seq: r.cells[0].textContent, time: r.cells[1].textContent,
        button: !!r.querySelector('button.approve'), why: r.textContent}))""")
    by = {r["rec"]: r for r in rows}
    assert by[rec_id]["state"] == "newest" and by[rec_id]["button"] and by[rec_id]["time"].endswith("Z")
    assert by[old]["state"] == "superseded" and not by[old]["button"] and "superseded by seq" in by[old]["why"]
    assert all(not r["button"] for r in rows if r["rec"] != rec_id)
    page.js("sessionStorage.clear()")
    page.js(f"document.querySelector('button.approve[data-rec=\"{rec_id}\"]').click()")
    review = page.wait("""(() => { const b = document.getElementById('confirm');
        return b && !b.hidden && {axes: Array.from(b.querySelectorAll('.confirm-axis')).map((a) => ({
            axis: a.dataset.axis, changes: Array.from(a.querySelectorAll('table.changes tbody tr'))
                                          .map((r) => [r.dataset.setting, r.cells[3].textContent]),
            margins: a.querySelectorAll('table.margins tbody tr').length})),
            checks: b.querySelectorAll('ul li').length, confirm: !!b.querySelector('button.confirm')}; })()""",
                       10, "the review before approving")
    assert [a["axis"] for a in review["axes"]] == AXES and review["confirm"] and review["checks"] >= 4
    for a in review["axes"]:
        assert {k for k, _ in a["changes"]} >= {"kpp", "kvp", "kvi"} and a["margins"] >= 6
        # a change in %, a setting switched on ("new"), the filters "changed" or "same"
        assert all(p.endswith("%") or p in ("new", "⚠ new", "changed", "⚠ changed", "same")
                   for _, p in a["changes"]), a
        assert any(p.endswith("%") for _, p in a["changes"]), a
    # nothing was sent by opening the review
    assert len(dash.api("/api/machines/mcu5x/requests")) == requests and rec_id in dash.pending()
    no_overflow(page)
    page.screenshot(shots / "approve-review-1440.png", full=False)
    page.size(*SIZES["390"])          # the same review on a phone
    page.js("document.getElementById('confirm').scrollIntoView()")
    no_overflow(page)
    page.screenshot(shots / "approve-review-390.png", full=False)
    page.size(*SIZES["1440"])
    page.js("document.querySelector('button.confirm').click()")
    act = page.wait("window.__machdr.lastAction", 15, "the refused approval")
    assert not act["ok"] and act["status"] == 401
    assert "not applied" in page.js("document.getElementById('msg').textContent")
    assert dash.gains() == before and rec_id in dash.pending()
    # a wrong token: refused as well, nothing changes
    page.js("""document.getElementById('token').value = 'not-the-token-at-all';
               document.getElementById('save-token').click();
               window.__machdr.lastAction = null;""")
    page.wait(f"!!document.querySelector('button.approve[data-rec=\"{rec_id}\"]')", 15, "the approve button")
    page.js(f"document.querySelector('button.approve[data-rec=\"{rec_id}\"]').click();"
            "document.querySelector('button.confirm').click()")
    act = page.wait("window.__machdr.lastAction", 15, "the second refused approval")
    assert act["status"] == 403 and dash.gains() == before
    # the right token, typed in as a person would
    page.js(f"""document.getElementById('token').value = {json.dumps(TOKEN)};
                document.getElementById('who').value = 'alice';
                document.getElementById('save-token').click();
                window.__machdr.lastAction = null;""")
    page.wait(f"!!document.querySelector('button.approve[data-rec=\"{rec_id}\"]')", 15, "the approve button")
    page.js(f"document.querySelector('button.approve[data-rec=\"{rec_id}\"]').click();"
            f"document.querySelector('button.confirm[data-rec=\"{rec_id}\"]').click()")
    act = page.wait("window.__machdr.lastAction", 60, "the approval")
    assert act["ok"], act
    assert act["body"]["request"]["who"] == "dashboard:alice"
    # after apply: the agent's verification result per axis (it re-captured each position loop)
    ver = page.wait("""(() => { const l = document.querySelectorAll('#after-apply li[data-axis]');
        return l.length && Array.from(l).map((x) => [x.dataset.axis, x.className, x.textContent]); })()""",
                    10, "the verification")
    assert [a for a, _, _ in ver] == AXES, ver
    reply = {x["axis"]: x for x in act["body"]["agent"]["verification"]["axes"]}
    for a, cls, text in ver:
        assert cls == ("ok" if reply[a]["ok"] else "bad"), (a, cls, reply[a])
        if reply[a].get("max_error_db") is not None:
            assert f"max {reply[a]['max_error_db']:.2f} dB" in text, text
    page.js("document.getElementById('after-apply').scrollIntoView()")
    page.screenshot(shots / "approve-verified-1440.png", full=False)
    tuned = {a["axis"]: a["recommended"]["after"] for a in dash.api("/api/machines/mcu5x/tuning")["axes"]}
    after = dash.gains()
    for a in AXES:
        assert Gains.model_validate(after[a]).same(Gains.model_validate(tuned[a])), a
    applied = [e for e in dash.audit() if e.action == "applied" and e.rec_id == rec_id]
    assert {e.axis for e in applied} == set(AXES)
    assert all("dashboard:alice" in e.reason for e in applied)
    # ...and it appears in the history view (the agent's audit report reaches the cloud)
    page.js("location.hash = '#history'")
    wait_for(lambda: page.js("History.refresh().then(() => (window.__machdr.history || [])"
                             ".filter((e) => e.kind === 'applied').length)") >= len(AXES),
             30, "the applied changes in the history view")
    rows = page.js("""Array.from(document.querySelectorAll('#history-table tbody tr'))
                      .map((r) => [r.dataset.kind, r.textContent])""")
    assert sum(1 for k, t in rows if k == "applied" and "dashboard:alice" in t) == len(AXES)
    assert any(k == "request" and "approve by dashboard:alice: done" in t for k, t in rows)
    page.screenshot(shots / "history.png", full=False)
    # the tuning view now says applied at the top of every axis, and nothing is approvable
    page.goto(dash.base + "/machines/mcu5x#tuning")
    page.wait("document.getElementById('rec-status') && "
              "document.getElementById('rec-status').textContent === 'applied'", 20,
              "the recommendation shown as applied")
    assert page.js("document.querySelectorAll('button.approve').length") == 0
    verdicts = page.js("Array.from(document.querySelectorAll('#verdicts li'))"
                       ".map((l) => [l.dataset.axis, l.textContent])")
    assert [a for a, _ in verdicts] == AXES and all("applied" in t and ("limited by" in t or "no constraint binds" in t)
                                                   for _, t in verdicts), verdicts
    # ...and each axis's verification as the agent reported it (its audit reached the cloud)
    wait_for(lambda: page.js("Tuning.refresh().then(() => Tuning.doc.verdicts.every((v) => v.verified))"), 30,
             "the verification in the verdicts")
    for v in dash.api("/api/machines/mcu5x/tuning")["verdicts"]:
        r = reply[v["axis"]]
        assert v["verified"]["ok"] == r["ok"]
        if r.get("max_error_db") is not None:
            assert v["verified"]["max_error_db"] == pytest.approx(r["max_error_db"], abs=0.006)
            assert "verified: measured within" in v["text"] or "FAILED" in v["text"]


def test_monitoring_strips_per_axis_with_units_stats_and_capturing(dash, page, shots):
    page.goto(dash.base + "/machines/mcu5x#monitoring")
    page.wait("window.__machdr.monitorBlocks > 0", 15, "the first monitoring block")
    b0, d0 = page.js("[window.__machdr.monitorBlocks, window.__machdr.draws]")
    time.sleep(2.0)
    b1, d1 = page.js("[window.__machdr.monitorBlocks, window.__machdr.draws]")
    assert (b1 - b0) / 2.0 >= 10 * len(AXES), f"{(b1 - b0) / 2.0:.0f} blocks/s for {len(AXES)} axes"
    assert (d1 - d0) / 2.0 >= 10, f"{(d1 - d0) / 2.0:.0f} redraws/s"
    strips = page.js("""Array.from(document.querySelectorAll('.strip')).map((s) => {
        const c = s.querySelector('canvas'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 0; i < d.length; i += 4)   // coloured (the curve), not grey (text, grid)
            if (d[i + 3] > 0 && Math.max(d[i], d[i + 1], d[i + 2]) - Math.min(d[i], d[i + 1], d[i + 2]) > 40) n++;
        return {axis: s.dataset.axis, unit: s.querySelector('.head .muted').textContent,
                stats: s.querySelector('.stats').textContent, state: s.querySelector('.state').textContent,
                ink: n}; })""")
    assert [s["axis"] for s in strips] == AXES            # the machine file's axes, in its order
    assert [s["unit"] for s in strips] == ["[µm]"] * 3 + ["[arcsec]"] * 2
    for s in strips:
        assert s["ink"] > 100 and "RMS" in s["stats"] and "peak" in s["stats"], s
    sizes = page.js("Object.values(Monitoring.rings).map((r) => r.n)")
    assert len(sizes) == len(AXES) and set(sizes) == {4096}
    # while Y is excited its strip says so
    t = threading.Thread(target=dash.capture, args=("Y", "monitor-test"))
    t.start()
    try:
        page.wait("document.querySelector('.strip[data-axis=\"Y\"] .state').textContent.includes('capturing')",
                  30, "Y shown capturing")
        page.screenshot(shots / "monitoring-1440.png", full=False)
    finally:
        t.join(120)
    page.wait("!document.querySelector('.strip[data-axis=\"Y\"] .state').textContent.includes('capturing')",
              30, "Y no longer capturing")
    page.size(*SIZES["390"])
    page.goto(dash.base + "/machines/mcu5x#monitoring")
    page.wait("window.__machdr.monitorBlocks > 20", 15, "monitoring on a phone")
    no_overflow(page)
    page.screenshot(shots / "monitoring-390.png", full=False)


def test_history_grouped_per_recommendation_and_trends(dash, page, shots):
    if not any(e["kind"] == "applied" for e in dash.api("/api/machines/mcu5x/history")):
        rec = dash.ensure_pending()   # run alone: one recommendation applied, as the approval test does
        assert dash.post("/api/machines/mcu5x/approve", {"rec_id": rec}, token=TOKEN).status == 200
        wait_for(lambda: any(e["kind"] == "applied" for e in dash.api("/api/machines/mcu5x/history")), 30,
                 "the applied changes in the history")
    page.goto(dash.base + "/machines/mcu5x#history")
    page.wait("document.querySelectorAll('#history-table tbody tr').length > 5", 15, "the history")
    caps = page.js("""Array.from(document.querySelectorAll('#history-table tbody tr[data-kind="capture"]'))
        .map((r) => ({id: r.dataset.id, mcap: (r.querySelector('a.mcap') || {}).href,
                      fox: (r.querySelector('a.foxglove') || {}).href}))""")
    stored = {c["capture_id"] for c in dash.api("/api/machines/mcu5x/captures")}
    assert sorted(c["id"] for c in caps) == sorted(stored)          # one row per capture
    for c in caps[:3]:
        r = dash.get(c["mcap"].split(str(dash.port), 1)[1])
        assert r.status == 200 and r.body.startswith(b"\x89MCAP0\r\n")
        assert c["fox"].startswith("https://app.foxglove.dev/") and "ds.url=" in c["fox"]
    assert page.js("document.querySelectorAll('#history-table tr[data-kind=\"applying\"]').length") == 0
    groups = page.js("""Array.from(document.querySelectorAll('#rec-groups tbody tr')).map((r) =>
        Array.from(r.querySelectorAll('[data-step]')).map((s) => s.dataset.step))""")
    assert groups and all(g[0] == "recommendation" for g in groups)
    assert any("applied" in g and g.index("applied") > g.index("pending") for g in groups), groups
    no_overflow(page)
    page.screenshot(shots / "history-1440.png", full=False)
    page.size(*SIZES["390"])
    page.goto(dash.base + "/machines/mcu5x#history")
    page.wait("document.querySelectorAll('#rec-groups tbody tr').length > 0", 15, "the history on a phone")
    no_overflow(page)
    page.screenshot(shots / "history-390.png", full=False)
    # trends: per axis its charts, with the applied recommendation marked (on a phone, then wide)
    page.js("location.hash = '#trends'")
    n = page.wait("""(() => { const a = document.querySelectorAll('#view-trends [data-axis]');
        return a.length === 5 && Array.from(a).map((x) => x.querySelectorAll('.uplot').length); })()""",
                  30, "the trends")
    assert all(k >= 3 for k in n), n
    # the same series as the API (a recommendation may still be arriving: then refreshed)
    wait_for(lambda: page.js("Trends.refresh().then(() => window.__machdr.trends)") == {
        a: len(p) for a, p in dash.api("/api/machines/mcu5x/trends")["axes"].items()}, 30, "the trends of the API")
    assert any(p["kind"] == "applied" for p in dash.api("/api/machines/mcu5x/trends")["axes"]["X"])
    no_overflow(page)
    page.screenshot(shots / "trends-390.png", full=False)
    page.size(*SIZES["1440"])
    page.goto(dash.base + "/machines/mcu5x#trends")
    page.wait("document.querySelectorAll('#view-trends .uplot').length >= 15", 30, "the trends")
    page.screenshot(shots / "trends-1440.png", full=False)


def test_a_stopped_agent_is_offline_and_its_stream_resumes_after_a_gap(dash, page, shots):
    """The agent stopped: the machine page and the fleet say offline (live liveliness), the
    strips say their data stopped; started again: the strips go on, the pause drawn as a gap."""
    from machdr.agent import control
    page.goto(dash.base + "/machines/mcu5x#monitoring")
    page.wait("window.__machdr.monitorBlocks > 20", 15, "the monitoring stream")
    assert page.js("Object.values(Monitoring.rings).every((r) => !r.gap.some((g) => g))")
    assert dash.stop("agent") == 0
    try:
        page.wait("document.getElementById('alive-text').textContent.includes('offline')", 30, "agent offline")
        page.wait("Array.from(document.querySelectorAll('.strip .state')).every((s) => "
                  "s.textContent.startsWith('no data for'))", 15, "the strips' data stopped")
        (m,) = [x for x in dash.api("/api/machines") if x["machine_id"] == "mcu5x"]
        assert not m["alive"] and m["alive_source"] == "live" and m["attention"][0]["text"] == "agent offline"
        page.screenshot(shots / "agent-stopped-1440.png", full=False)
    finally:
        dash.start("agent")
        wait_for(lambda: control.daemon_running(dash.state), 30, "the agent's control socket")
    page.wait("Object.values(Monitoring.rings).filter((r) => r.gap.some((g) => g)).length === 5", 30,
              "the stream back, after a gap on every axis")
    page.wait("document.getElementById('alive-text').textContent.includes('alive')", 30, "alive again")
    wait_for(lambda: any(m["machine_id"] == "mcu5x" and m["alive"] for m in dash.api("/api/machines")), 30,
             "mcu5x alive on the fleet")
    page.screenshot(shots / "agent-back-gap-1440.png", full=False)


def test_api_page_lists_the_endpoints(dash, page, shots):
    page.goto(dash.base + "/api")
    page.wait("window.__machdr.ready", 10, "the API page")
    text = page.js("document.body.textContent")
    assert "/api/machines/{mid}/approve" in text and "/api/events" in text
    page.screenshot(shots / "api.png", full=False)

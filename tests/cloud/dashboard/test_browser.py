"""The dashboard as a person uses it, in Debian's headless Chromium driven over the DevTools
protocol: fleet page, tuning view with every axis's gains and plots, live monitoring plot, and
an approval refused without the token and applied with it. Screenshots of each view are kept."""

from __future__ import annotations

import json

import pytest

from tests.cloud.dashboard.dashcdp import CHROMIUM, Browser
from tests.cloud.dashboard.dashsys import TOKEN, wait_for

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not CHROMIUM.exists(),
                                 reason="/usr/bin/chromium is not installed "
                                        "(apt-get install -y chromium)")]
AXES = ["X", "Y", "Z", "A", "C"]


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
    p = browser.page()
    yield p
    p.close()


def test_fleet_page_lists_the_machine_alive(dash, pending, page, shots):
    page.goto(dash.base + "/")
    page.wait("window.__machdr.ready", 15, "the fleet table")
    page.wait("window.__machdr.events.hello >= 1", 10, "the live stream")
    row = page.js("""(() => { const r = document.querySelector('tr[data-machine="mcu5x"]');
        return r && {alive: r.querySelector('td.alive').textContent,
                     link: r.querySelector('a').getAttribute('href'),
                     text: r.textContent}; })()""")
    assert row and row["link"] == "/machines/mcu5x" and "alive" in row["alive"]
    assert "pending" in row["text"]
    assert page.js("document.getElementById('live').className") == "dot on"
    page.screenshot(shots / "fleet.png", full=False)


def test_tuning_view_shows_every_axis_gains_and_its_plots(dash, pending, page, shots):
    api = dash.api("/api/machines/mcu5x/tuning")
    page.goto(dash.base + "/machines/mcu5x#tuning")
    page.wait("window.__machdr.tuning", 15, "the tuning view")
    shown = page.js("""Array.from(document.querySelectorAll('.axis[id^="axis-"]')).map((box) => {
        const cells = (sel) => Array.from(box.querySelectorAll(sel + ' td')).map((t) => t.textContent);
        return {axis: box.id.slice(5), after: cells('table.gains tr.after'),
                current: cells('table.gains tr.current'), params: box.querySelectorAll('table.params tr').length,
                binding: (box.querySelector('.binding') || {}).textContent,
                tracking: cells('table.tracking tr.after')}; })""")
    assert [s["axis"] for s in shown] == AXES
    for s, a in zip(shown, api["axes"]):
        after = a["recommended"]["after"]
        assert s["after"][0] == "recommended"
        for cell, k in zip(s["after"][1:4], ("kpp", "kvp", "kvi")):
            assert float(cell) == pytest.approx(after[k], rel=1e-4), (s["axis"], k)
        for cell, k in zip(s["current"][1:4], ("kpp", "kvp", "kvi")):
            assert float(cell) == pytest.approx(a["current"][k], rel=1e-4), (s["axis"], k)
        assert s["params"] > 5
        assert s["binding"] == ("; ".join(a["recommended"]["binding_words"]) or "no constraint binds")
        tr = a["recommended"]["predicted"]["tracking"]   # the predicted tracking, as the API has it
        assert float(s["tracking"][3]) == pytest.approx(tr["circle_radial_um"], abs=0.051), s["axis"]
        assert float(s["tracking"][4]) == pytest.approx(tr["following_um"], abs=0.51), s["axis"]
    n = 2 * len(AXES) + len(api["circle"])
    imgs = page.wait(f"""(() => {{ const im = Array.from(document.querySelectorAll('img[data-figure]'));
        return im.length === {n} && im.every((i) => i.complete) &&
               im.map((i) => ({{name: i.dataset.figure, w: i.naturalWidth, h: i.naturalHeight}})); }})()""",
                     60, "every figure to load")
    for im in imgs:
        assert im["w"] > 500 and im["h"] > 300, im
    assert {i["name"] for i in imgs} >= {f"bode_{a}.png" for a in AXES}
    assert page.js("document.querySelectorAll('button.approve').length") == 1
    page.screenshot(shots / "tuning.png", full=False)
    page.screenshot(shots / "tuning-full.png")


def test_monitoring_plot_receives_updates(dash, page, shots):
    page.goto(dash.base + "/machines/mcu5x#monitoring")
    page.wait("window.__machdr.monitorBlocks > 0", 15, "the first monitoring block")
    import time
    b0, d0 = page.js("[window.__machdr.monitorBlocks, window.__machdr.draws]")
    time.sleep(2.0)
    b1, d1 = page.js("[window.__machdr.monitorBlocks, window.__machdr.draws]")
    assert (b1 - b0) / 2.0 >= 10 * len(AXES), f"{(b1 - b0) / 2.0:.0f} blocks/s for {len(AXES)} axes"
    assert (d1 - d0) / 2.0 >= 10, f"{(d1 - d0) / 2.0:.0f} redraws/s"
    # the curves are on the canvases (coloured pixels, not a blank plot) and memory is bounded
    ink = page.js("""['plot-fe', 'plot-cur'].map((id) => { const c = document.getElementById(id);
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0 && Math.abs(d[i] - d[i + 2]) > 60) n++;
        return n; })""")
    assert all(n > 500 for n in ink), ink
    sizes = page.js("Object.values(Monitoring.rings).map((r) => r.n)")
    assert len(sizes) == len(AXES) and set(sizes) == {4096}
    page.screenshot(shots / "monitoring.png", full=False)


def test_approve_needs_review_and_confirmation_refuses_superseded_then_applies(dash, page, shots):
    """Two pending: the superseded one has no button; the newest's button opens the review (no
    request sent yet); confirming without the token, with a wrong one, then with the right one.
    Approving uses up the pending recommendation: later tests that need one get a new one."""
    old, rec_id = dash.supersede()
    before, requests = dash.gains(), len(dash.api("/api/machines/mcu5x/requests"))
    page.goto(dash.base + "/machines/mcu5x#tuning")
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
        assert all(p.endswith("%") for _, p in a["changes"]), a
    # nothing was sent by opening the review
    assert len(dash.api("/api/machines/mcu5x/requests")) == requests and dash.pending()[-1] == rec_id
    page.screenshot(shots / "approve-review-1440.png", full=False)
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
    # after apply: the verification result per axis (the test agent's verify is off: it says so)
    ver = page.wait("""(() => { const l = document.querySelectorAll('#after-apply li[data-axis]');
        return l.length && Array.from(l).map((x) => x.textContent); })()""", 10, "the verification")
    assert len(ver) == len(AXES) and all("verif" in v for v in ver), ver
    tuned = {a["axis"]: a["recommended"]["after"] for a in dash.api("/api/machines/mcu5x/tuning")["axes"]}
    after = dash.gains()
    for a in AXES:
        assert after[a] == pytest.approx(tuned[a]), a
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


def test_api_page_lists_the_endpoints(dash, page, shots):
    page.goto(dash.base + "/api")
    page.wait("window.__machdr.ready", 10, "the API page")
    text = page.js("document.body.textContent")
    assert "/api/machines/{mid}/approve" in text and "/api/events" in text
    page.screenshot(shots / "api.png", full=False)

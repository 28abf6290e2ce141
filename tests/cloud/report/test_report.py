"""The report of a real history: self-contained page, every plot embedded and on disk, every
axis in the tables, the history complete, the numbers those of the recommendation."""

from __future__ import annotations

import base64
import io
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

from machdr.cloud import plots
from machdr.cloud.report import ReportError, circle_figures, write_report
from machdr.cloud.store import Store

pytestmark = pytest.mark.slow

AXES = ["X", "Y", "Z", "A", "C"]
PLANES = ["XY", "XZ", "YZ"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _html(report: Path) -> str:
    return report.read_text(encoding="utf-8")


def _imgs(page: str) -> list[str]:
    return re.findall(r"<img\b[^>]*>", page)


def _png(uri_or_bytes) -> np.ndarray:
    data = uri_or_bytes
    if isinstance(data, str):
        assert data.startswith("data:image/png;base64,"), data[:40]
        data = base64.b64decode(data.split(",", 1)[1], validate=True)
    assert data.startswith(PNG_MAGIC)
    return mpimg.imread(io.BytesIO(data), format="png")


def test_page_is_self_contained(report):
    page = _html(report)
    assert not re.search(r"https?://", page, re.I), "the page refers to the network"
    assert not re.search(r"<(script|link|iframe|object|embed)\b", page, re.I)
    assert not re.search(r"url\(", page), "CSS must not load anything"
    assert "Content-Security-Policy" in page and "default-src 'none'" in page
    imgs = _imgs(page)
    assert len(imgs) == 2 * len(AXES) + len(PLANES)
    for tag in imgs:
        src = re.search(r'src="([^"]+)"', tag).group(1)
        px = _png(src)
        assert px.shape[0] > 300 and px.shape[1] > 600
        assert px[..., :3].std() > 0.05, "a blank image"


def test_plots_are_also_png_files_beside_the_page(report):
    page = _html(report)
    names = ([f"bode_{a}.png" for a in AXES] + [f"position_loop_{a}.png" for a in AXES]
             + [f"circle_{p}.png" for p in PLANES])
    embedded = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    on_disk = {n: (report.parent / n).read_bytes() for n in names}
    assert sorted(p.name for p in report.parent.glob("*.png")) == sorted(names)
    for n, blob in on_disk.items():
        _png(blob)
        assert base64.b64encode(blob).decode() in embedded, n
        assert n in page   # the caption names its file


def test_every_axis_in_the_summary_and_its_own_section(report, tuned):
    page = _html(report)
    summary = page.split("<h2>Summary</h2>", 1)[1].split("</table>", 1)[0]
    for a in AXES:
        assert f'<a href="#axis-{a}">{a}</a>' in summary
        assert f'id="axis-{a}"' in page
    assert summary.count("identified") == len(AXES)
    sections = re.split(r'<h2 id="axis-', page)[1:]
    assert [s[0] for s in sections] == AXES
    for s in sections:
        s = s.split('<h2 id="circle"', 1)[0]
        assert "Identified parameters" in s and "Gains before and after tuning" in s
        assert "±1σ" in s and "Jm, motor inertia" in s and "fit error" in s
    # linear axes report the table; the warnings of every model are on the page
    for s in sections[:3]:
        assert "K, transmission stiffness" in s and "table resonance" in s
    for m in tuned["store"].latest_models("mcu5x").values():
        for w in m["model"]["warnings"]:
            assert _esc(w) in page


def _esc(s: str) -> str:
    import html
    return html.escape(s, quote=True)


def test_gains_and_bandwidths_are_the_recommendation(report, tuned):
    page = _html(report)
    doc = tuned["store"].recommendations("mcu5x")[-1]["design"]
    for a in doc["axes"]:
        sec = page.split(f'id="axis-{a["axis"]}"', 1)[1].split("<h2", 1)[0]
        assert f"{a['after']['kpp']:.5g}" in sec and f"{a['after']['kvi']:.5g}" in sec
        assert f"{a['predicted']['position']['bw_hz']:.2f}" in sec
        assert f"{a['predicted_before']['position']['bw_hz']:.2f}" in sec
        assert "status <b>applied</b>" in sec
        tr0, tr1 = a["predicted_before"]["tracking"], a["predicted"]["tracking"]
        assert "tracking on the circle test R 10 mm at 6000 mm/min" in sec
        assert f"<td>{tr0['circle_radial_um']:.1f}</td>" in sec and f"<td>{tr1['following_um']:.0f}</td>" in sec


def test_one_verdict_per_axis_at_the_top_in_plain_words(report, tuned):
    """Applied, whether verified (this history has no verification by the agent), and what binds
    in words; the velocity peak is in the gains table; an infeasible limit is explained."""
    page = _html(report)
    top = page.split('<h2 id="verdicts">', 1)[1].split("<h2>Summary</h2>", 1)[0]
    assert page.index('id="verdicts"') < page.index("<h2>Summary</h2>")
    items = re.findall(r'<li class="verdict (\w+)" data-axis="(\w)">(.*?)</li>', top)
    assert [a for _, a, _ in items] == AXES
    doc = {a["axis"]: a for a in tuned["store"].recommendations("mcu5x")[-1]["design"]["axes"]}
    for level, axis, text in items:
        assert "seq 1 applied" in text and "not verified yet" in text, text
        if doc[axis]["binding"]:
            assert "limited by the " in text or "limited by K" in text, text
        assert "vel_" not in text and "pos_" not in text        # words, not constraint names
        assert level in ("ok", "warn")
    assert "peak vel [dB]" in page


def test_position_loop_shows_the_verification_capture_where_there_is_one(report):
    page = _html(report)
    caption = lambda a: re.search(  # noqa: E731
        rf"<figcaption>{a}: closed position loop.*?</figcaption>", page).group(0)
    for a in ("X", "C"):      # re-captured at the applied gains
        assert "no verification capture" not in caption(a)
    for a in ("Y", "Z", "A"):
        assert "no verification capture" in caption(a)


def test_history_table_lists_every_event(report, tuned):
    page = _html(report)
    hist = page.split('<h2 id="history">', 1)[1]
    store = tuned["store"]
    ev = store.history("mcu5x")
    assert hist.count("<tr>") == len(ev) + 1
    for c in store.captures("mcu5x"):
        assert c["capture_id"] in hist
    for r in store.recommendations("mcu5x"):
        assert r["rec_id"][:12] in hist
    applied = [c for c in store.changes("mcu5x") if c["action"] == "applied"]
    assert {c["axis"] for c in applied} == set(AXES)
    assert hist.count("<td class=\"l\">applied</td>") == len(applied)
    assert "reason: auto policy: within bounds and margins" in hist


def test_circle_errors_drawn_are_the_recommendation_s(tuned):
    rec = tuned["store"].recommendations("mcu5x")[-1]
    figs, rows = circle_figures(tuned["machine"], rec, "model")
    assert [r["plane"] for r in rows] == PLANES and len(figs) == 3
    for r in rows:
        for w in ("before", "after"):
            assert r["max_um"][w] == pytest.approx(r["doc"][w]["radial_error_um_max_abs"], rel=1e-9)
        assert r["magnification"] >= 1
        assert f"magnified ×{r['magnification']:g}" in figs[rows.index(r)].caption


def test_circle_on_the_simulator_agrees_with_the_model(tuned):
    """The time-domain circle on the simulated TNC640 (true plant, friction, quantisation)
    lands within 15 % of the identified model's steady-state prediction, or within 2 µm where the
    feedforward leaves only a few µm: there the friction reversals and the encoder's quantisation,
    which the linear model leaves out, are the floor (docs/simulator.md)."""
    rec = tuned["store"].recommendations("mcu5x")[-1]
    figs, rows = circle_figures(tuned["machine"], rec, "simulator")
    assert len(figs) == 3 and "simulated TNC640" in figs[0].caption
    for r in rows:
        for w in ("before", "after"):
            assert r["max_um"][w] == pytest.approx(r["doc"][w]["radial_error_um_max_abs"], rel=0.15, abs=2.0)


@pytest.mark.parametrize("radius_m, err_m, expected", [
    (1e-3, 10e-6, 20.0),      # 0.3 mm / 10 µm = 30 -> 20
    (1e-3, 1e-6, 200.0),      # 300 -> 200
    (1e-3, 0.4e-3, 1.0),      # already large: no magnification
    (1e-3, 0.0, 1.0)])
def test_magnification_is_a_round_number(radius_m, err_m, expected):
    assert plots.magnification(radius_m, err_m) == expected


def test_an_axis_without_model_and_a_missing_file_are_reported_not_fatal(tuned, tmp_path):
    """A history with only X's capture (no model yet) and a capture row whose file is gone."""
    src = tuned["store"].captures("mcu5x", "X")[0]
    store = Store(tmp_path / "data" / "history.db")
    for cid, path in ((src["capture_id"], src["path"]), ("gone-1", "captures/none.mcap")):
        store.add_capture(cid, "mcu5x", "X", src["loops"], src["sha256"], path, src["bytes"],
                          False, src["meta"])
    out = write_report(store, tuned["data_dir"], "mcu5x", tmp_path / "out")
    page = out.read_text(encoding="utf-8")
    assert page.count("not identified yet") == len(AXES)
    assert "no recommendation with a circular test yet" in page
    assert _imgs(page) == [] and "gone-1" in page
    store.close()


def test_unknown_machine_or_empty_history_is_a_report_error(tuned, tmp_path):
    with pytest.raises(ReportError, match="no machine file known for 'nope'"):
        write_report(tuned["store"], tuned["data_dir"], "nope", tmp_path)
    empty = Store(tmp_path / "empty.db")
    with pytest.raises(ReportError, match="no captures of machine 'mcu5x'"):
        write_report(empty, tuned["data_dir"], "mcu5x", tmp_path)
    empty.close()

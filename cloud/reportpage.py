"""The report's HTML page: self-contained (images as data URIs, inline style, no script), per
axis the identified parameters, gains and loop metrics before/after, the figures, the circular
test and the tuning history (paper Figures 7, 8, 11b, 13)."""

from __future__ import annotations

import base64
import datetime as dt
import html
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from machdr.shared.machine import Machine


@dataclass
class Figure:
    """One plot: its PNG file name, caption and bytes."""

    name: str
    caption: str
    data: bytes


@dataclass
class AxisPart:
    """One axis's section of the report: what the history says of it, and its figures."""

    axis: str
    kind: str
    model: dict | None = None            # the latest model row of the history
    tuned: dict | None = None            # this axis in the latest recommendation's document
    rec: dict | None = None              # that recommendation row
    figures: list[Figure] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def utc(t: float | None) -> str:
    if t is None:
        return "-"
    return dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%SZ")


def esc(x) -> str:
    return html.escape(str(x), quote=True)


# --- the page ----------------------------------------------------------------------------------

UNITS = {"jm": "kg·m²", "bm": "N·m·s/rad", "mt": "kg", "ct": "N·s/m", "k": "N/m",
         "k_mt": "N/(m·kg)", "ct_mt": "N·s/(m·kg)", "mass_ratio": "–"}
NAMES = {"jm": "Jm, motor inertia", "bm": "Bm, motor viscous damping", "mt": "Mt, table mass",
         "ct": "Ct, table damping", "k": "K, transmission stiffness",
         "k_mt": "K/Mt", "ct_mt": "Ct/Mt", "mass_ratio": "Mt·R²/Je"}
# Nothing may be fetched: images are data URIs, the style is inline, there is no script.
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:0 auto;max-width:1180px;
padding:0 18px 40px;color:#1b1b1b;line-height:1.4}
h1{margin:18px 0 4px}h2{border-bottom:2px solid #1f4e9c;padding-bottom:3px;margin-top:34px}
h3{margin:18px 0 6px;font-size:1.02em}
table{border-collapse:collapse;margin:6px 0 12px;font-size:13px}
th,td{border:1px solid #c9c9c9;padding:3px 7px;text-align:right;vertical-align:top}
th{background:#eef2f9}td:first-child{white-space:nowrap}td.l,th.l{text-align:left}
tr.after td{background:#f1f8f1}tr.fails td{background:#fdecea}
figure{margin:10px 0 18px}figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:13px;color:#444}
.warn{background:#fff4e0;border-left:4px solid #e69500;padding:4px 10px;margin:4px 0;
font-size:13px}.note{color:#555;font-size:13px}.meta{color:#555;font-size:13px}
nav a{margin-right:12px}code{font-size:12px}
ul.verdicts{list-style:none;padding:0}li.verdict{border-left:4px solid #888;padding:3px 9px;margin:3px 0}
li.verdict.ok{border-color:#1a7a36}li.verdict.warn{border-color:#e69500}li.verdict.bad{border-color:#b3261e;background:#fdecea}
"""


def _n(v, fmt: str = ".4g", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    text = format(v, fmt)
    if text.startswith("-") and float(text) == 0:   # no "-0.00" for a value that rounds to 0
        text = text[1:]
    return f"{text}{' ' + unit if unit else ''}"


def _table(head: list[str], rows: list[list], cls: list[str] | None = None,
           left: int = 1) -> str:
    th = "".join(f'<th class="l">{esc(h)}</th>' if i < left else f"<th>{esc(h)}</th>"
                 for i, h in enumerate(head))
    body = []
    for k, r in enumerate(rows):
        tds = "".join(f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>"
                      for i, c in enumerate(r))
        attr = f' class="{cls[k]}"' if cls and cls[k] else ""
        body.append(f"<tr{attr}>{tds}</tr>")
    return f"<table><thead><tr>{th}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _figure(f: Figure) -> str:
    return (f'<figure><img src="{data_uri(f.data)}" alt="{esc(f.caption)}">'
            f'<figcaption>{esc(f.caption)} File: <code>{esc(f.name)}</code></figcaption></figure>')


def _params_table(md: dict) -> str:
    rows = []
    p, se = md.get("params") or {}, md.get("stderr") or {}
    for k in ("jm", "bm", "mt", "ct", "k"):
        if k in p:
            v, s = p[k], se.get(k)
            rel = f"{100 * s / abs(v):.2g} %" if v and s is not None else "–"
            rows.append([esc(NAMES[k]), _n(v), _n(s, ".2g"), rel, esc(UNITS[k])])
    eff = md.get("effective") or {}
    if md.get("kind") == "linear" and eff:
        for k, name in (("jm", "Je = Jm + Mt·R², effective inertia"),
                        ("bm", "Be = Bm + Ct·R², effective damping")):
            v, s = eff.get(k), eff.get(f"{k}_stderr")
            rel = f"{100 * s / abs(v):.2g} %" if v and s is not None else "–"
            rows.append([esc(name), _n(v), _n(s, ".2g"), rel, esc(UNITS[k])])
    g = md.get("groups") or {}
    for k in ("k_mt", "ct_mt", "mass_ratio"):
        if g.get(k) is not None:
            v, s = g[k], g.get(f"{k}_stderr")
            rel = f"{100 * s / abs(v):.2g} %" if v and s is not None else "–"
            rows.append([esc(NAMES[k]), _n(v), _n(s, ".2g"), rel, esc(UNITS[k])])
    if md.get("resonance_hz") is not None:
        rows.append(["table resonance", _n(md["resonance_hz"], ".2f"), "", "", "Hz"])
        rows.append(["table damping ratio ζ", _n(md.get("damping_ratio"), ".3f"), "", "", "–"])
    fr = md.get("friction")
    if fr:
        v, s = fr.get("coulomb"), fr.get("stderr")
        rows.append(["Coulomb friction", _n(v), _n(s, ".2g"),
                     f"{100 * s / abs(v):.2g} %" if v and s is not None else "–",
                     esc(fr.get("unit", ""))])
    rows.append(["fit error (weighted RMS, complex log)", _n(md.get("fit_error"), ".4f"), "", "", "–"])
    rows.append(["mean coherence γ² over the fitted band", _n(md.get("coherence_mean"), ".3f"),
                 "", "", "–"])
    return _table(["parameter", "value", "±1σ", "±1σ rel.", "unit"], rows)


def _pred(pr: dict, loop: str, key: str, fmt: str) -> str:
    return _n(((pr or {}).get(loop) or {}).get(key), fmt)


def _peak(pr: dict, loop: str) -> str:
    """A closed-loop peak; 0 dB to rounding is none (the response never rises above DC)."""
    v = ((pr or {}).get(loop) or {}).get("peak_db")
    return "–" if v is None else "none" if v < 0.005 else _n(v, ".2f")


def _verdicts_html(verdicts: list[dict]) -> str:
    """One line per axis: applied or not, verified by how much, what binds (plain words)."""
    icon = {"ok": "✔", "warn": "⚠", "bad": "✖", "note": "ℹ"}
    items = "".join(f'<li class="verdict {esc(v["level"])}" data-axis="{esc(v["axis"])}">'
                    f'{icon.get(v["level"], "•")} <b>{esc(v["axis"])}:</b> {esc(v["text"])}</li>'
                    for v in verdicts)
    return f'<ul class="verdicts">{items}</ul>'


def _tuning_table(t: dict) -> str:
    rows = []
    for label, g, pr in (("before", t["before"], t.get("predicted_before")),
                         ("after", t["after"], t.get("predicted"))):
        rows.append([label, _n(g["kpp"], ".5g"), _n(g["kvp"], ".5g"), _n(g["kvi"], ".5g"),
                     _pred(pr, "position", "bw_hz", ".2f"), _pred(pr, "velocity", "bw_hz", ".1f"),
                     _pred(pr, "velocity", "gm_db", ".1f"), _pred(pr, "velocity", "pm_deg", ".1f"),
                     _pred(pr, "position", "gm_db", ".1f"), _pred(pr, "position", "pm_deg", ".1f"),
                     _peak(pr, "velocity"), _peak(pr, "position")])
    head = ["gains", "Kpp [1/s]", "Kvp [A·s/rad]", "Kvi [A/rad]", "BW pos [Hz]", "BW vel [Hz]",
            "GM vel [dB]", "PM vel [°]", "GM pos [dB]", "PM pos [°]", "peak vel [dB]", "peak pos [dB]"]
    return _table(head, rows, ["", "after"]) + _tracking_table(t)


WORST_COLS = (("velocity", "gm_db", "GM vel [dB]", ".2f"), ("velocity", "pm_deg", "PM vel [°]", ".1f"),
              ("velocity", "peak_db", "peak vel [dB]", ".3f"), ("position", "gm_db", "GM pos [dB]", ".2f"),
              ("position", "pm_deg", "PM pos [°]", ".1f"), ("position", "peak_db", "peak pos [dB]", ".3f"))


def _price(r: dict) -> str:
    """The price of robustness in bandwidth, in one line (nothing without a robust design)."""
    if not r.get("nominal_bw_hz"):
        return ""
    return (f'<p class="meta">price of robustness: the axis alone reaches {r["nominal_bw_hz"]:.3f} Hz '
            f'on its nominal plant, {r["robust_bw_hz"]:.3f} Hz on every case '
            f'({-(r.get("price_pct") or 0.0):+.1f} %); its group runs at {r["group_bw_hz"]:.3f} Hz</p>')


def _worst_table(t: dict) -> str:
    """The nominal metrics beside their worst over the cases the design was made to hold on,
    which case gave each, and the cases (nothing where the design has no worst case)."""
    pr = t.get("predicted") or {}
    w = pr.get("worst")
    if not w:
        return ""
    case = w.get("case") or {}
    rows = [["nominal"] + [_n((pr.get(lp) or {}).get(k), f) for lp, k, _, f in WORST_COLS],
            [f"worst of {esc(w.get('cases'))} cases"]
            + [_n((w.get(lp) or {}).get(k), f) for lp, k, _, f in WORST_COLS],
            ["which case"] + [esc(case.get(f"{lp}.{k}", "–")) for lp, k, _, _ in WORST_COLS]]
    labels = [c.get("label", "") for c in t.get("cases") or []]
    unstable = [lp for lp in ("velocity", "position") if not (w.get(lp) or {}).get("stable", True)]
    return ('<h3>Worst case</h3><p class="meta">the design holds on '
            f'{esc(w.get("cases"))} plants: ' + esc(", ".join(labels) or "–") + "</p>"
            + _price(t.get("robustness") or {})
            + _table(["metrics"] + [h for _, _, h, _ in WORST_COLS], rows, ["", "after", ""])
            + "".join(f'<div class="warn">⚠ the {lp} loop is unstable in one of the cases</div>'
                      for lp in unstable))


def _schedule_table(t: dict) -> str:
    """The settings at each support point of a scheduled design (nothing where there is none)."""
    from .dashboard.approval import schedule
    sc = schedule(t)
    if not sc:
        return ""
    rows, cls = [], []
    for p in sc["points"]:
        pct = p["vs_after_pct"]
        rows.append([_n(p["position_mm"], ".1f", "mm")]
                    + [_n(p["settings"][k], ".5g") + ("" if pct[k] is None else f" ({pct[k]:+.1f} %)")
                       for k in sc["settings"]]
                    + [_n(p["bw_hz"], ".3f", "Hz"), _n(p["worst_pos_gm_db"], ".2f", "dB"),
                       "✖ misses " + esc(", ".join(p["missed"])) if p["missed"] else "✔ holds"])
        cls.append("fails" if p["missed"] else "")
    head = ["position"] + [sc["words"][k] + (f" [{sc['units'][k]}]" if sc["units"][k] else "")
                           for k in sc["settings"]] + ["bandwidth", "worst pos. GM", ""]
    return ('<h3>Scheduled settings</h3><p class="meta">written at these support points along the '
            "travel and interpolated linearly between them (the change from the one set after "
            "tuning in brackets)</p>" + _table(head, rows, cls))


def _spread_table(t: dict) -> str:
    """The run-to-run spread over repeated capture sets, with the issue's targets (nothing
    where the axis was captured once)."""
    sp = t.get("spread")
    if not sp:
        return ""
    from .spread import WORDS
    rows, cls = [], []
    for k, q in list((sp.get("params") or {}).items()) + list((sp.get("gains") or {}).items()):
        rel = q.get("rel_std")
        tgt = q.get("target")
        rows.append([esc(WORDS.get(k, k)), esc(q.get("n")), _n(q.get("mean"), ".6g"), _n(q.get("std"), ".3g"),
                     "–" if rel is None else f"{100 * rel:.3g} %",
                     "–" if q.get("rel_range") is None else f"{100 * q['rel_range']:.3g} %",
                     "–" if tgt is None else f"≤ {100 * tgt:g} %",
                     "⚠ exceeded" if q.get("exceeded") else ("✔" if tgt is not None else "")])
        cls.append("fails" if q.get("exceeded") else "")
    coh = ("" if sp.get("coherence_min") is None else
           f"; coherence γ² over the fitted band: min {_n(sp['coherence_min'], '.3f')}, "
           f"mean {_n(sp.get('coherence_mean'), '.3f')}")
    warns = "".join(f'<div class="warn spread">⚠ {esc(x)}</div>' for x in sp.get("warnings") or [])
    return (f'<h3>Run-to-run spread</h3><p class="meta">{esc(sp.get("sets"))} capture sets at one '
            f"position, each identified and designed alone{coh}.</p>" + warns
            + _table(["quantity", "n", "mean", "std", "std rel.", "range rel.", "target", ""], rows, cls))


def _tracking_table(t: dict) -> str:
    """Tracking x/x_ref before and after, and the circle test it was predicted for."""
    tr = [((t.get(k) or {}).get("tracking") or {}) for k in ("predicted_before", "predicted")]
    if not any(tr):
        return ""
    rows = [[label, _n(x.get("peak_db"), ".2f"), _n(x.get("bw_hz"), ".2f"),
             _n(x.get("circle_radial_um"), ".1f"), _n(x.get("following_um"), ".0f")]
            for label, x in zip(("before", "after"), tr)]
    test = next((x for x in tr if x.get("radius_mm")), {})
    caption = (f'<p class="meta">tracking on the circle test R {_n(test.get("radius_mm"), "g")} mm at '
               f'{_n(test.get("feed_mm_min"), "g")} mm/min (linear model)</p>')
    return caption + _table(["tracking", "peak T [dB]", "BW T [Hz]", "radial [µm]", "following [µm]"],
                            rows, ["", "after"])


def _axis_html(part: AxisPart) -> str:
    out = [f'<h2 id="axis-{esc(part.axis)}">Axis {esc(part.axis)} ({esc(part.kind)})</h2>']
    for n in part.notes:
        out.append(f'<p class="note">{esc(n)}</p>')
    if part.model:
        md = part.model["model"]
        out.append(f'<p class="meta">model #{esc(part.model["model_id"])} of '
                   f'{esc(utc(part.model["created_at"]))} from captures '
                   f'{esc(", ".join(part.model["capture_ids"]))}; solver {esc(md.get("solver"))}, '
                   f'table mass {esc(md.get("mt_source") or "n/a")}.</p>')
        for w in md.get("warnings") or []:
            out.append(f'<div class="warn">⚠ {esc(w)}</div>')
        drift = part.model.get("drift") or {}
        if drift.get("message"):
            flag = "⚠ drift" if drift.get("flag") else "change"
            out.append(f'<div class="{"warn" if drift.get("flag") else "note"}">{flag} since the '
                       f'previous model: {esc(drift["message"])}</div>')
        out.append("<h3>Identified parameters</h3>" + _params_table(md))
    if part.tuned:
        from .dashboard.approval import constraint_words
        t, r = part.tuned, part.rec
        lim = t.get("limits") or {}
        words = "; ".join(constraint_words(b, lim.get(b)) for b in t.get("binding") or [])
        out.append(f"<h3>Gains before and after tuning</h3><p class=\"meta\">recommendation "
                   f"seq {esc(r.get('seq'))} <code>{esc(r['rec_id'])}</code> of {esc(utc(r['created_at']))}, status "
                   f"<b>{esc(r['status'])}</b>, method {esc(t.get('method'))}; limited by: "
                   f"{esc(words or 'no constraint binds')}.</p>")
        out.append(_tuning_table(t))
        out.append(_worst_table(t))
        out.append(_spread_table(t))
        out.append(_schedule_table(t))
        for x in t.get("infeasible") or []:
            x = x if isinstance(x, dict) else {"reason": str(x)}
            what = constraint_words(x.get("constraint", ""), x.get("limit"))
            out.append(f'<div class="warn">⚠ could not meet {esc(what)}'
                       f': {esc(x.get("reason", ""))} The design relaxed it, and the agent\'s check does not hold '
                       "a peak the cloud reports infeasible: it passing is not a contradiction.</div>")
        v = t.get("verified") or {}
        if v and not v.get("agree", True):
            out.append('<div class="warn">⚠ python-control disagrees with the engine\'s '
                       "metrics for this design</div>")
    out += [_figure(f) for f in part.figures]
    return "\n".join(out)


def _change(tuned: dict, gain: str) -> str:
    """``before → after`` of one gain of a tuned axis ("–" if the axis was not tuned)."""
    if not tuned:
        return "–"
    return f"{_n(tuned['before'][gain], '.5g')} → {_n(tuned['after'][gain], '.5g')}"


def _summary(parts: list[AxisPart]) -> str:
    rows = []
    for p in parts:
        md = (p.model or {}).get("model") or {}
        t = p.tuned or {}
        bw0 = _pred(t.get("predicted_before"), "position", "bw_hz", ".2f") if t else "–"
        bw1 = _pred(t.get("predicted"), "position", "bw_hz", ".2f") if t else "–"
        rows.append([f'<a href="#axis-{esc(p.axis)}">{esc(p.axis)}</a>', esc(p.kind),
                     "identified" if p.model else "no model",
                     _n(md.get("fit_error"), ".4f"), _n(md.get("coherence_mean"), ".3f"),
                     _n(md.get("resonance_hz"), ".1f"), _change(t, "kpp"), _change(t, "kvp"), _change(t, "kvi"),
                     f"{bw0} → {bw1}", str(len(md.get("warnings") or []))])
    head = ["axis", "kind", "state", "fit error", "γ² mean", "f_res [Hz]", "Kpp [1/s]",
            "Kvp [A·s/rad]", "Kvi [A/rad]", "BW pos [Hz]", "warnings"]
    return _table(head, rows, left=3)


def _circle_html(figs: list[Figure], rows: list[dict]) -> str:
    out = ['<h2 id="circle">Circular test (paper Fig. 13, Table 8)</h2>']
    if not rows:
        return out[0] + '<p class="note">no recommendation with a circular test yet.</p>'
    body = []
    for r in rows:
        d = r["doc"]
        body.append([esc(r["plane"]), _n(r["radius_mm"], "g"), _n(r["freq_hz"], "g"),
                     _n(d["before"].get("radial_error_um_max_abs"), ".2f"),
                     _n(d["after"].get("radial_error_um_max_abs"), ".2f"),
                     _n(d["before"].get("radial_error_um_mean"), ".2f"),
                     _n(d["after"].get("radial_error_um_mean"), ".2f"),
                     _n(r["max_um"]["before"], ".2f"), _n(r["max_um"]["after"], ".2f"),
                     _n(r["roundness_um"]["before"], ".2f"), _n(r["roundness_um"]["after"], ".2f"),
                     f"×{r['magnification']:g}"])
    out.append('<p class="meta">Predicted by the recommendation (analytic steady state) and '
               f"as drawn ({esc(rows[0]['source'])}). Radial errors e = r − R and roundness (max r − min r) in µm. "
               "max |e| counts the whole circle shrinking (the mean e, a lag both axes share) as well as its "
               "distortion; roundness is what matching the axes improves, so a better roundness can come with "
               "a larger max |e|.</p>")
    out.append(_table(["plane", "R [mm]", "f [Hz]", "max |e| before", "max |e| after",
                       "mean e before", "mean e after", "drawn: max before", "drawn: max after",
                       "roundness before", "roundness after", "magnification"], body))
    out += [_figure(f) for f in figs]
    return "\n".join(out)


def _gains_text(g) -> str:
    if not isinstance(g, dict) or not g:
        return "–"
    names = ("kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff", "coulomb_ff", "ff_time_s")
    out = " ".join(f"{k}={_n(g.get(k), '.5g')}" for k in names if k in g)
    n = len(g.get("filters") or ())
    return out + (f" {n} filter{'s' if n > 1 else ''}" if n else "")


def _short_id(kind: str, ident: str) -> str:
    """Capture ids and model numbers in full; uuids of recommendations and changes to 12."""
    return ident if kind in ("capture", "model") else ident[:12]


def _history_html(events: list[dict], captures: list[dict], models: list[dict],
                  recs: list[dict]) -> str:
    caps = {c["capture_id"]: c for c in captures}
    mods = {str(m["model_id"]): m for m in models}
    rs = {r["rec_id"]: r for r in recs}
    rows = []
    for e in events:
        kind, d = e["kind"], e["detail"] or {}
        if kind == "capture":
            c = caps.get(e["id"], {})
            text = (f"loops {', '.join(d.get('loops') or [])}; gains "
                    f"{_gains_text((c.get('meta') or {}).get('gains'))}"
                    + ("; ABORTED" if d.get("aborted") else "")
                    + (f": {d['reason']}" if d.get("aborted") and d.get("reason") else "")
                    + ("" if c else "; taken by the agent, not received by the cloud yet"))
        elif kind == "model":
            md = (mods.get(e["id"]) or {}).get("model") or {}
            text = (f"fit error {_n(md.get('fit_error'), '.4f')}, γ² {_n(md.get('coherence_mean'), '.3f')}"
                    f", {len(md.get('warnings') or [])} warning(s)"
                    + (f"; {d['drift']['message']}" if (d.get("drift") or {}).get("message") else ""))
        elif kind == "recommendation":
            p = (rs.get(e["id"]) or {}).get("payload") or {}
            text = (f"status {d.get('status')}, group bandwidth {_n(d.get('bw_hz'), '.2f', 'Hz')}; "
                    f"reason: {p.get('reason', '–')}")
        elif kind == "capture_refused":   # by ingest: unsigned, forged, another machine's key
            text = f"not stored: {d.get('reason') or '–'}"
        else:   # changes reported by the agent: applied, refused, rolled_back, ...
            text = (f"{_gains_text(d.get('before'))} → {_gains_text(d.get('after'))}; "
                    f"reason: {d.get('reason') or '–'}"
                    + (f"; rec {str(d['rec_id'])[:12]}" if d.get("rec_id") else ""))
        rows.append([esc(utc(e["at"])), esc(kind), esc(e["axis"] or "all"),
                     f"<code>{esc(_short_id(kind, str(e['id'])))}</code>", esc(text)])
    return ('<h2 id="history">Tuning history (paper Fig. 11b)</h2>'
            + _table(["time (UTC)", "event", "axis", "id", "detail"], rows, left=5))


def page(m: Machine, parts: list[AxisPart], cfigs: list[Figure], crows: list[dict],
          events: list[dict], captures: list[dict], models: list[dict], recs: list[dict],
          generated_utc: str, seconds: float, verdicts: list[dict] | None = None) -> str:
    nav = " ".join([f'<a href="#axis-{esc(p.axis)}">{esc(p.axis)}</a>' for p in parts]
                   + ['<a href="#circle">circle test</a>', '<a href="#history">history</a>'])
    body = [f"<h1>Machine Dr. report: {esc(m.machine.name)} (<code>{esc(m.id)}</code>)</h1>",
            f'<p class="meta">generated {esc(generated_utc)}; {len(captures)} captures, '
            f"{len(models)} models, {len(recs)} recommendations in the history.</p>",
            f"<nav>{nav}</nav>"]
    if verdicts:
        body += ['<h2 id="verdicts">Verdict per axis</h2>', _verdicts_html(verdicts)]
    body += ["<h2>Summary</h2>", _summary(parts)]
    body += [_axis_html(p) for p in parts]
    body.append(_circle_html(cfigs, crows))
    body.append(_history_html(events, captures, models, recs))
    body.append(f'<p class="meta">made by <code>machdr-cloud report</code> in {seconds:.1f} s; '
                "plots are also in the PNG files beside this page.</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>Machine Dr. report {esc(m.id)}</title><style>{CSS}</style></head>"
            "<body>\n" + "\n".join(body) + "\n</body></html>\n")

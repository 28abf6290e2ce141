"""What the dashboard shows, shaped from the cloud's history and the live fleet view.

Plain functions over a :class:`~machdr.cloud.store.Store` (and a ``Fleet`` snapshot when Zenoh is
connected) returning JSON-ready dicts: the same documents the pages draw and scripts read.
SI units throughout (gains as the drive takes them, bandwidths in Hz as the tuner reports them).
"""

from __future__ import annotations

from typing import get_args

from machdr.shared.jsonsafe import plain
from machdr.shared.recommendation import Action

# history event kinds, as the store names them: captures, models, recommendations, every audit
# action the agents report, and the dashboard's own requests
KINDS = ("capture", "model", "recommendation", *(a for a in get_args(Action) if a != "capture"),
         "request")


clean = plain   # the API modules call it views.clean


def _last_capture(store, mid: str) -> dict | None:
    caps = store.captures(mid)
    if not caps:
        return None
    c = caps[-1]
    return {"capture_id": c["capture_id"], "axis": c["axis"], "at": c["received_at"],
            "loops": c["loops"], "aborted": c["aborted"]}


def _rec_brief(r: dict | None) -> dict | None:
    if r is None:
        return None
    p = r["payload"]
    return {"rec_id": r["rec_id"], "created_at": r["created_at"], "status": r["status"],
            "applied": r["status"] == "applied", "bw_hz": r["bw_hz"], "reason": p.get("reason", ""),
            "axes": [a["axis"] for a in p.get("axes", [])]}


def _drift(store, mid: str) -> list[dict]:
    out = []
    for axis, m in store.latest_models(mid).items():
        d = m.get("drift") or {}
        if d.get("message"):
            out.append({"axis": axis, "flag": bool(d.get("flag")), "message": d["message"]})
    return out


def machine_row(store, row: dict, live: dict | None) -> dict:
    """One machine of the fleet page; ``live`` is its entry of ``Fleet.snapshot()`` if seen."""
    mid = row["machine_id"]
    status = (live or {}).get("status") or row.get("info") or {}
    recs = store.recommendations(mid)
    axes = sorted(set(store.latest_models(mid)) | set(status.get("gains") or {})
                  | {c["axis"] for c in store.captures(mid)})
    alive_live = (live or {}).get("alive")
    return {"machine_id": mid, "name": row.get("name") or status.get("machine_name") or "",
            "alive": bool(alive_live) if alive_live is not None else bool(row.get("alive")),
            "alive_source": "live" if alive_live is not None else "history",
            "first_seen": row.get("first_seen"), "last_seen": row.get("last_seen"),
            "policy": status.get("policy"), "pending": status.get("pending") or [],
            "gains": status.get("gains") or {}, "last_applied": status.get("last_applied"),
            "axes": axes, "last_capture": _last_capture(store, mid),
            "last_recommendation": _rec_brief(recs[-1] if recs else None),
            "drift": _drift(store, mid), "monitor": (live or {}).get("axes") or {}}


def fleet(store, snapshot: dict | None) -> list[dict]:
    """Every machine seen: the history's machines and those only the live view knows."""
    live = (snapshot or {}).get("machines", {})
    rows = {r["machine_id"]: r for r in store.machines()}
    for mid in live:
        rows.setdefault(mid, {"machine_id": mid, "name": "", "alive": 0, "info": {}})
    return [clean(machine_row(store, rows[mid], live.get(mid))) for mid in sorted(rows)]


def known(store, snapshot: dict | None, mid: str) -> bool:
    return mid in (snapshot or {}).get("machines", {}) or any(
        r["machine_id"] == mid for r in store.machines())


def _latest_rec_of(recs: list[dict], axis: str) -> tuple[dict | None, dict | None]:
    """The newest recommendation sent for ``axis`` (a ``no_change`` one was not sent)."""
    for r in reversed(recs):
        if r["status"] == "no_change":
            continue
        for a in (r["design"] or {}).get("axes", []):
            if a.get("axis") == axis:
                return r, a
    return None, None


def _params(md: dict) -> list[dict]:
    """Identified parameters with their 1σ (the report's table as data)."""
    out = []
    p, se = md.get("params") or {}, md.get("stderr") or {}
    for k in ("jm", "bm", "mt", "ct", "k"):
        if k in p:
            out.append({"name": k, "value": p[k], "stderr": se.get(k), "group": "params"})
    eff = md.get("effective") or {}
    for k in ("jm", "bm"):
        if k in eff:
            out.append({"name": f"{k}_eff", "value": eff[k], "stderr": eff.get(f"{k}_stderr"),
                        "group": "effective"})
    g = md.get("groups") or {}
    for k in ("k_mt", "ct_mt", "mass_ratio"):
        if g.get(k) is not None:
            out.append({"name": k, "value": g[k], "stderr": g.get(f"{k}_stderr"), "group": "groups"})
    fr = md.get("friction") or {}
    if fr.get("coulomb") is not None:
        out.append({"name": "coulomb", "value": fr["coulomb"], "stderr": fr.get("stderr"),
                    "group": "friction", "unit": fr.get("unit")})
    for o in out:
        v, s = o["value"], o["stderr"]
        o["rel_stderr"] = abs(s / v) if v and s is not None else None
    return out


def figure_names(axis_entry: dict) -> list[str]:
    return [f["name"] for f in axis_entry["figures"]]


def tuning(store, machine, mid: str, status: dict | None) -> dict:
    """Per axis: model with uncertainty, current and recommended gains, predictions before and
    after, binding and infeasible constraints, and the figures that can be drawn."""
    recs = store.recommendations(mid)
    models = store.latest_models(mid)
    current = (status or {}).get("gains") or {}
    names = list(machine.axes) if machine is not None else sorted(set(models) | set(current))
    axes = []
    for a in names:
        m = models.get(a)
        rec, t = _latest_rec_of(recs, a)
        md = (m or {}).get("model") or {}
        ver = f"{(m or {}).get('model_id', 0)}-{(rec or {}).get('rec_id', '')[:12]}"
        figs = []
        if m is not None:
            figs.append({"name": f"bode_{a}.png", "title": f"{a}: measured FRF with coherence vs model",
                         "url": f"/api/machines/{mid}/figures/bode_{a}.png?v={ver}"})
        if m is not None and t is not None:
            figs.append({"name": f"position_loop_{a}.png",
                         "title": f"{a}: closed position loop before/after",
                         "url": f"/api/machines/{mid}/figures/position_loop_{a}.png?v={ver}"})
        axes.append({
            "axis": a, "kind": (machine.axes[a].kind if machine is not None and a in machine.axes
                                else md.get("kind")),
            "model": None if m is None else {
                "model_id": m["model_id"], "created_at": m["created_at"],
                "capture_ids": m["capture_ids"], "params": _params(md),
                "resonance_hz": md.get("resonance_hz"), "damping_ratio": md.get("damping_ratio"),
                "fit_error": md.get("fit_error"), "coherence_mean": md.get("coherence_mean"),
                "solver": md.get("solver"), "mt_source": md.get("mt_source"),
                "warnings": md.get("warnings") or [], "drift": m.get("drift") or {}},
            "current": current.get(a) or (t or {}).get("before"),
            "current_source": "agent" if a in current else ("recommendation" if t else None),
            "recommended": None if t is None else {
                "rec_id": rec["rec_id"], "status": rec["status"], "created_at": rec["created_at"],
                "method": t.get("method"), "before": t["before"], "after": t["after"],
                "predicted_before": t.get("predicted_before") or {},
                "predicted": t.get("predicted") or {}, "binding": t.get("binding") or [],
                "infeasible": t.get("infeasible") or [], "limits": t.get("limits") or {},
                "verified": (t.get("verified") or {}).get("agree")},
            "figures": figs,
            "notes": ([] if m else ["not identified yet: no model in the history"])
                     + ([] if t or not m else ["not tuned yet: no recommendation covers this axis"]),
        })
    sent = [r for r in recs if r["status"] != "no_change"]
    last = sent[-1] if sent else None
    doc = (last or {}).get("design") or {}
    rec_c = next((r for r in reversed(sent) if (r["design"] or {}).get("circle")), None)
    circle = []
    for c in ((rec_c or {}).get("design") or {}).get("circle", []):
        circle.append({**c, "figure": {"name": f"circle_{c['plane']}.png",
                                       "url": f"/api/machines/{mid}/figures/circle_{c['plane']}.png"
                                              f"?v={rec_c['rec_id'][:12]}"}})
    return clean({"machine_id": mid, "recommendation": _rec_brief(last),
                  "groups": doc.get("groups") or [], "pending": (status or {}).get("pending") or [],
                  "axes": axes, "circle": circle})


def _rec_axes(payload: dict) -> list[str]:
    return [a.get("axis") for a in payload.get("axes", [])]


def history(store, mid: str, requests: list[dict], axis: str | None = None,
            kinds: list[str] | None = None, limit: int | None = None) -> list[dict]:
    """The history in time order, with the dashboard's own requests; filtered by axis and kind.

    A recommendation names every axis it covers (``axes``), so filtering by axis keeps it.
    """
    recs = {r["rec_id"]: r for r in store.recommendations(mid)}
    caps = {c["capture_id"]: c for c in store.captures(mid)}
    ev = []
    for e in store.history(mid):
        e = dict(e)
        if e["kind"] == "recommendation":
            p = (recs.get(e["id"]) or {}).get("payload") or {}
            e["axes"] = _rec_axes(p)
            e["detail"] = {**(e["detail"] or {}), "reason": p.get("reason", "")}
        elif e["kind"] == "capture":
            c = caps.get(e["id"]) or {}
            e["axes"] = [e["axis"]]
            if c:   # a capture the agent reported but whose file has not arrived: no link
                e["download"] = f"/api/machines/{mid}/captures/{e['id']}.mcap"
            e["detail"] = {**(e["detail"] or {}), "bytes": c.get("bytes"),
                           "gains": (c.get("meta") or {}).get("gains")}
        else:   # an agent's change; one without an axis concerns its whole recommendation
            rid = (e["detail"] or {}).get("rec_id")
            e["axes"] = ([e["axis"]] if e.get("axis") else
                         _rec_axes((recs.get(rid) or {}).get("payload") or {}))
        ev.append(e)
    for r in requests:
        ev.append({"at": r["at"], "kind": "request", "axis": r.get("axis"), "id": r["request_id"],
                   "axes": ([r["axis"]] if r.get("axis") else
                            _rec_axes((recs.get(r.get("rec_id")) or {}).get("payload") or {})),
                   "detail": {"action": r["action"], "who": r["who"], "outcome": r["outcome"],
                              "rec_id": r.get("rec_id"), "reason": r.get("detail", "")}})
    if axis:
        ev = [e for e in ev if axis in e["axes"]]
    if kinds:
        ev = [e for e in ev if e["kind"] in kinds]
    ev.sort(key=lambda e: e["at"] or 0.0)
    if limit:
        ev = ev[-limit:]
    return clean(ev)


def captures(store, mid: str, axis: str | None = None) -> list[dict]:
    return clean([{"capture_id": c["capture_id"], "axis": c["axis"], "loops": c["loops"],
                   "bytes": c["bytes"], "aborted": c["aborted"], "received_at": c["received_at"],
                   "sha256": c["sha256"], "gains": (c.get("meta") or {}).get("gains"),
                   "download": f"/api/machines/{mid}/captures/{c['capture_id']}.mcap"}
                  for c in store.captures(mid, axis)])

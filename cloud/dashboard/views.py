"""What the dashboard shows, shaped from the cloud's history and the live fleet view.

Plain functions over a :class:`~machdr.cloud.store.Store` (and a ``Fleet`` snapshot when Zenoh is
connected) returning JSON-ready dicts: the same documents the pages draw and scripts read.
SI units throughout (gains as the drive takes them, bandwidths in Hz as the tuner reports them).
"""

from __future__ import annotations

from typing import get_args

from machdr.shared.jsonsafe import plain
from machdr.shared.recommendation import Action

from . import approval

# history event kinds, as the store names them: captures, models, recommendations, every audit
# action the agents report, and the dashboard's own requests
KINDS = ("capture", "model", "recommendation", *(a for a in get_args(Action) if a != "capture"),
         "request")


clean = plain   # the API modules call it views.clean
# Foxglove's web app opens a remote MCAP file given its URL (the dashboard's download link);
# the link leaves this dashboard, nothing is fetched from there by the page itself
FOXGLOVE = "https://app.foxglove.dev/~/view?ds=remote-file&ds.url="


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
    return {"rec_id": r["rec_id"], "seq": r.get("seq"), "created_at": r["created_at"],
            "status": r["status"],
            "applied": r["status"] == "applied", "bw_hz": r["bw_hz"], "reason": p.get("reason", ""),
            "axes": [a["axis"] for a in p.get("axes", [])]}


def _drift(store, mid: str) -> list[dict]:
    out = []
    for axis, m in store.latest_models(mid).items():
        d = m.get("drift") or {}
        if d.get("message"):
            out.append({"axis": axis, "flag": bool(d.get("flag")), "message": d["message"]})
    return out


def _axis_info(machine) -> list[dict]:
    """The machine file's axes: kind and following-error limit (SI: m, or rad on rotary axes)."""
    if machine is None:
        return []
    return [{"axis": a, "kind": ax.kind, "max_following_error_si": ax.max_following_error_si}
            for a, ax in machine.axes.items()]


def _attention(row: dict, recs: list[dict], changes: list[dict], machine) -> list[dict]:
    """What needs a person on this machine, worst first: {level (bad/warn/ok), text}."""
    out = []
    if not row["alive"]:
        out.append({"level": "bad", "text": "agent offline" if row["alive_source"] == "live" else
                    "no live view: last seen " + (approval.utc(row.get("last_seen")) or "never")})
    ver = approval.verification([c for c in changes if c["action"] in ("verified", "rolled_back")])
    failed = sorted(a for a, v in ver.items() if not v["ok"])
    if failed:
        out.append({"level": "bad", "text": "verification failed on " + ", ".join(failed)})
    if row["pending"]:
        out.append({"level": "warn", "text": f"{len(row['pending'])} recommendation(s) waiting for approval"})
    for d in row["drift"]:
        if d["flag"]:
            out.append({"level": "warn", "text": f"drift on {d['axis']}: {d['message']}"})
    sent = [r for r in recs if r["status"] != "no_change"]
    if sent:
        inf = sorted({f"{a['axis']} {i.get('constraint')}" for a in (sent[-1]["design"] or {}).get("axes", [])
                      for i in a.get("infeasible") or []})
        if inf:
            out.append({"level": "warn", "text": "infeasible constraint: " + ", ".join(inf)})
    for a, mon in (row["monitor"] or {}).items():
        lim = machine.axes[a].max_following_error_si if machine is not None and a in machine.axes else None
        if lim and mon.get("fe_max") and mon["fe_max"] > 0.5 * lim:
            out.append({"level": "warn", "text": f"{a} following error {mon['fe_max'] / lim:.0%} of its limit"})
    if ver and not failed:
        out.append({"level": "ok", "text": "last verification passed: " + ", ".join(
            f"{a} {v['max_error_db']:.2f} dB" for a, v in sorted(ver.items()) if v["max_error_db"] is not None)})
    return out


def machine_row(store, row: dict, live: dict | None, machine=None) -> dict:
    """One machine of the fleet page; ``live`` is its entry of ``Fleet.snapshot()`` if seen."""
    mid = row["machine_id"]
    status = (live or {}).get("status") or row.get("info") or {}
    recs = store.recommendations(mid)
    axes = sorted(set(store.latest_models(mid)) | set(status.get("gains") or {})
                  | {c["axis"] for c in store.captures(mid)})
    alive_live = (live or {}).get("alive")
    out = {"machine_id": mid, "name": row.get("name") or status.get("machine_name") or "",
            # without a live view the history's flag is only its last word: never "alive" (a
            # stopped agent would look alive for ever), but when it was last seen
            "alive": bool(alive_live) if alive_live is not None else False,
            "alive_history": bool(row.get("alive")),
            "alive_source": "live" if alive_live is not None else "history",
            "first_seen": row.get("first_seen"), "last_seen": row.get("last_seen"),
            "policy": status.get("policy"), "pending": status.get("pending") or [],
            "gains": status.get("gains") or {}, "last_applied": status.get("last_applied"),
            "axes": axes, "last_capture": _last_capture(store, mid),
            "last_recommendation": _rec_brief(recs[-1] if recs else None),
            "drift": _drift(store, mid), "monitor": (live or {}).get("axes") or {},
            "axis_info": _axis_info(machine)}
    out["attention"] = _attention(out, recs, store.changes(mid), machine)
    rank = {"bad": 100, "warn": 10, "ok": 0}
    out["attention_score"] = sum(rank[x["level"]] for x in out["attention"])
    return out


def fleet(store, snapshot: dict | None, machine_of=None) -> list[dict]:
    """Every machine seen: the history's machines and those only the live view knows."""
    live = (snapshot or {}).get("machines", {})
    rows = {r["machine_id"]: r for r in store.machines()}
    for mid in live:
        rows.setdefault(mid, {"machine_id": mid, "name": "", "alive": 0, "info": {}})
    return [clean(machine_row(store, rows[mid], live.get(mid), machine_of(mid) if machine_of else None))
            for mid in sorted(rows)]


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


def _last_capture_of(store, mid: str) -> dict[str, str]:
    """The newest capture id per axis (part of a figure's cache key: a new capture redraws)."""
    out = {}
    for c in store.captures(mid):
        out[c["axis"]] = c["capture_id"]
    return out


def tuning(store, machine, mid: str, status: dict | None, live: bool = False) -> dict:
    """Per axis: model with uncertainty, current and recommended gains, predictions before and
    after, binding and infeasible constraints, the figures that can be drawn, and a verdict;
    every recommendation with its place (newest, superseded, refused) and what approving does."""
    recs = store.recommendations(mid)
    models = store.latest_models(mid)
    current = (status or {}).get("gains") or {}
    pending = (status or {}).get("pending") or []
    lims = {a: approval.machine_limits(machine, a) for a in (machine.axes if machine is not None else ())}
    listed = approval.recommendations(recs, store.changes(mid), pending, current, live, lims)
    caps = _last_capture_of(store, mid)
    names = list(machine.axes) if machine is not None else sorted(set(models) | set(current))
    axes = []
    for a in names:
        m = models.get(a)
        rec, t = _latest_rec_of(recs, a)
        md = (m or {}).get("model") or {}
        ver = f"{(m or {}).get('model_id', 0)}-{(rec or {}).get('rec_id', '')[:12]}-{caps.get(a, '')[-12:]}"
        figs = []
        if m is not None:
            figs.append({"name": f"bode_{a}.png", "title": f"{a}: measured FRF with coherence vs model",
                         "url": f"/api/machines/{mid}/figures/bode_{a}.png?v={ver}"})
        if m is not None and t is not None:
            figs.append({"name": f"position_loop_{a}.png",
                         "title": f"{a}: closed position loop before/after",
                         "url": f"/api/machines/{mid}/figures/position_loop_{a}.png?v={ver}"})
        entry = next((r for r in listed if rec and r["rec_id"] == rec["rec_id"]), None)
        running = next((r for r in listed if r["status"] == "applied"
                        and any(x["axis"] == a for x in r["axes"])), None)
        axes.append({
            "axis": a, "kind": (machine.axes[a].kind if machine is not None and a in machine.axes
                                else md.get("kind")),
            "verdict": approval.verdict(a, m, entry, running),
            "plots": None if m is None else f"/api/machines/{mid}/plots/{a}?v={ver}",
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
                "rec_id": rec["rec_id"], "seq": rec.get("seq"), "status": rec["status"],
                "created_at": rec["created_at"],
                "method": t.get("method"), "before": t["before"], "after": t["after"],
                "changes": approval.changes(t["before"], t["after"]),
                "margins": approval.margins_vs_limits(t),
                "predicted_before": t.get("predicted_before") or {},
                "predicted": t.get("predicted") or {}, "binding": t.get("binding") or [],
                "binding_words": [approval.constraint_words(b, (t.get("limits") or {}).get(b))
                                  for b in t.get("binding") or []],
                "infeasible": t.get("infeasible") or [], "limits": t.get("limits") or {},
                "worst": approval.worst_case(t, lims.get(a)), "spread": approval.spread(t),
                "schedule": approval.schedule(t),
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
                                              f"?v={rec_c['rec_id'][:12]}"},
                       "plot": f"/api/machines/{mid}/plots/circle?v={rec_c['rec_id'][:12]}"})
    return clean({"machine_id": mid, "recommendation": _rec_brief(last),
                  "groups": doc.get("groups") or [], "pending": pending, "live": live,
                  "recommendations": listed, "verdicts": [a["verdict"] for a in axes],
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
    models = {str(m["model_id"]): m["model"] or {} for m in store.models(mid)}
    ev = []
    for e in store.history(mid):
        e = dict(e)
        if e["kind"] == "recommendation":
            p = (recs.get(e["id"]) or {}).get("payload") or {}
            e["axes"] = _rec_axes(p)
            e["rec_id"], e["seq"] = e["id"], (recs.get(e["id"]) or {}).get("seq")
            e["detail"] = {**(e["detail"] or {}), "reason": p.get("reason", "")}
        elif e["kind"] == "capture":
            c = caps.get(e["id"]) or {}
            e["axes"] = [e["axis"]]
            if c:   # a capture the agent reported but whose file has not arrived: no link
                e["download"] = f"/api/machines/{mid}/captures/{e['id']}.mcap"
                e["foxglove"] = FOXGLOVE   # + the absolute URL of the download, encoded
            e["detail"] = {**(e["detail"] or {}), "bytes": c.get("bytes"),
                           "gains": (c.get("meta") or {}).get("gains")}
        elif e["kind"] == "model":
            md = models.get(e["id"]) or {}
            e["axes"] = [e["axis"]]
            e["detail"] = {**(e["detail"] or {}), "fit_error": md.get("fit_error"),
                           "coherence_mean": md.get("coherence_mean"),
                           "warnings": md.get("warnings") or []}
        else:   # an agent's change; one without an axis concerns its whole recommendation
            rid = (e["detail"] or {}).get("rec_id")
            e["rec_id"], e["seq"] = rid, (recs.get(rid) or {}).get("seq")
            e["axes"] = ([e["axis"]] if e.get("axis") else
                         _rec_axes((recs.get(rid) or {}).get("payload") or {}))
        ev.append(e)
    for r in requests:
        ev.append({"at": r["at"], "kind": "request", "axis": r.get("axis"), "id": r["request_id"],
                   "rec_id": r.get("rec_id"), "seq": (recs.get(r.get("rec_id")) or {}).get("seq"),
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

"""What a person must see before approving gains: each recommendation's place, its changes, checks.

Plain functions over the store's rows (recommendations, the agents' audit changes) and the
agent's live status (current gains, pending ids). A recommendation is *superseded* when a newer
one (higher seq) covers one of its axes; *stale* when the gains it was computed from are not
those the axis has now (the agent would refuse it). Only the newest, pending, not stale one is
approvable; :func:`refusal` is the same rule for the API (409).
"""

from __future__ import annotations

import re
import time

from machdr.shared.gains import SETTING_NAMES, UNITS

LARGE_PCT = 50.0        # a change of a setting this large (%) is flagged for a second look
DONE = ("applied", "refused", "rolled_back")

# constraint -> (words, predicted loop, metric, sense): ">=" a minimum, "<=" a maximum
CONSTRAINTS = {
    "vel_gm_db": ("velocity-loop gain margin", "velocity", "gm_db", ">=", "dB"),
    "vel_pm_deg": ("velocity-loop phase margin", "velocity", "pm_deg", ">=", "°"),
    "vel_peak_db": ("velocity-loop resonance peak", "velocity", "peak_db", "<=", "dB"),
    "pos_gm_db": ("position-loop gain margin", "position", "gm_db", ">=", "dB"),
    "pos_pm_deg": ("position-loop phase margin", "position", "pm_deg", ">=", "°"),
    "pos_peak_db": ("position-loop overshoot peak", "position", "peak_db", "<=", "dB"),
    "bw_ratio": ("velocity bandwidth over position bandwidth", None, None, ">=", "×"),
    "tracking_peak_db": ("tracking peak |x/x_ref|", "tracking", "peak_db", "<=", "dB"),
}
# what a prediction may miss its limit by and still hold: the tuner's search precision
TOL = {"dB": 0.01, "°": 0.05, "×": 1e-3}
SETTING_WORDS = {"kpp": "Kpp", "kvp": "Kvp", "kvi": "Kvi", "vel_ff": "velocity feedforward",
                 "acc_ff": "acceleration feedforward", "vis_ff": "viscous feedforward",
                 "coulomb_ff": "Coulomb feedforward", "ff_time_s": "feedforward time"}
AGENT_CHECKS = ("the gains it was computed from are the axis's gains now (not stale)",
                "every setting inside the machine file's bounds",
                "each gain changes at most ×2 in one step",
                "margins and peaks recomputed by the agent from the model the recommendation carries")
_CLI = re.compile(r"`machdr-agent apply [0-9a-f]+` to apply")   # the agent's hint for its CLI
_VERIFIED = re.compile(r"\b([XYZUVWABC]): (?:max ([0-9.eE+-]+) dB|([^;]*))")


def constraint_words(name: str, limit=None) -> str:
    """A binding or infeasible constraint in plain words, e.g. "the velocity-loop gain margin
    (at least 10 dB)" or "Kvp at its upper bound"."""
    m = re.fullmatch(r"(kpp|kvp|kvi)_(min|max)", name)
    if m:
        return f"{SETTING_WORDS[m[1]]} at its {'lower' if m[2] == 'min' else 'upper'} bound"
    if name not in CONSTRAINTS:
        return name.replace("_", " ")
    words, _, _, sense, unit = CONSTRAINTS[name]
    if limit is None:
        return f"the {words}"
    return f"the {words} ({'at least' if sense == '>=' else 'at most'} {limit:g} {unit})"


def utc(t: float | None) -> str | None:
    return None if t is None else time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime(t))


def _value(pred: dict, name: str):
    words, loop, metric, _, _ = CONSTRAINTS[name]
    if name == "bw_ratio":
        v, p = (pred.get("velocity") or {}).get("bw_hz"), (pred.get("position") or {}).get("bw_hz")
        return v / p if v and p else None
    return (pred.get(loop) or {}).get(metric)


def margins_vs_limits(axis_doc: dict) -> list[dict]:
    """Each limit of the design with the predicted value after, and whether it holds."""
    pred, out = axis_doc.get("predicted") or {}, []
    infeasible = {i.get("constraint") for i in axis_doc.get("infeasible") or []}
    limits = axis_doc.get("limits") or {}
    for name in CONSTRAINTS:
        limit = limits.get(name)
        if limit is None:
            continue
        v, sense, tol = _value(pred, name), CONSTRAINTS[name][3], TOL[CONSTRAINTS[name][4]]
        ok = None if v is None else (v >= limit - tol if sense == ">=" else v <= limit + tol)
        before = _value(axis_doc.get("predicted_before") or {}, name)
        out.append({"constraint": name, "words": constraint_words(name, limit), "limit": limit,
                    "sense": sense, "unit": CONSTRAINTS[name][4], "before": before, "after": v,
                    "ok": ok, "infeasible": name in infeasible})
    return out


def machine_limits(machine, axis: str) -> dict | None:
    """The limits an axis's design must hold on every case: its machine file's [tuning] (a
    robust design's own ``limits`` are those it tightened to meet them)."""
    if machine is None or axis not in machine.axes:
        return None
    t = machine.tuning_for(axis)
    return {c: getattr(t, c) for c in CONSTRAINTS if isinstance(getattr(t, c, None), (int, float))}


def worst_case(axis_doc: dict, limits: dict | None = None) -> dict | None:
    """The design's worst case beside its nominal prediction, per limited loop metric: the
    limit (``limits``: the machine file's, see :func:`machine_limits`), nominal, worst, which
    case gave it and whether the worst holds the limit (without ``limits``: broken where the
    cloud reported it infeasible on a case); the cases' labels. None where the design holds on
    the nominal plant only."""
    pred = axis_doc.get("predicted") or {}
    w = pred.get("worst")
    if not w:
        return None
    case, rows = w.get("case") or {}, []
    missed = {i.get("constraint") for i in axis_doc.get("infeasible") or []
              if str(i.get("reason", "")).startswith("robust")}
    for name, (_, loop, metric, sense, unit) in CONSTRAINTS.items():
        if loop not in ("velocity", "position"):
            continue
        v, lim = (w.get(loop) or {}).get(metric), (limits or {}).get(name)
        ok = (False if name in missed else None) if v is None or lim is None else (
            v >= lim - TOL[unit] if sense == ">=" else v <= lim + TOL[unit])
        rows.append({"constraint": name, "words": CONSTRAINTS[name][0], "unit": unit, "sense": sense,
                     "limit": lim, "nominal": (pred.get(loop) or {}).get(metric), "worst": v,
                     "case": case.get(f"{loop}.{metric}"), "ok": ok})
    return {"cases": w.get("cases"), "labels": [c.get("label") for c in axis_doc.get("cases") or []],
            "price": axis_doc.get("robustness") or None,
            "rows": rows, "unstable": [lp for lp in ("velocity", "position")
                                       if not (w.get(lp) or {}).get("stable", True)]}


def spread(axis_doc: dict) -> dict | None:
    """The run-to-run spread of the design (as stored), its quantities as rows with their words;
    None where the axis was captured once."""
    sp = axis_doc.get("spread")
    if not sp:
        return None
    from ..spread import WORDS
    rows = [{"quantity": k, "words": WORDS.get(k, SETTING_WORDS.get(k, k)), "kind": kind, **q}
            for kind in ("params", "gains") for k, q in (sp.get(kind) or {}).items()]
    return {"sets": sp.get("sets"), "position": sp.get("position"), "capture_ids": sp.get("capture_ids") or [],
            "coherence_min": sp.get("coherence_min"), "coherence_mean": sp.get("coherence_mean"),
            "warnings": sp.get("warnings") or [], "rows": rows}


SCHEDULED = ("kpp", "kvp", "kvi", "vel_ff", "acc_ff", "vis_ff", "coulomb_ff")


def schedule(axis_doc: dict) -> dict | None:
    """The settings a scheduled design writes at each support point along the travel, each
    setting's change from ``after`` (the one set it runs between recommendations on a control
    without schedules) in %, and each point's bandwidth, worst position GM and what it misses;
    None where the design is not scheduled."""
    sch = axis_doc.get("schedule")
    if not sch:
        return None
    after = axis_doc.get("after") or {}
    info = {p.get("position_mm"): p for p in axis_doc.get("schedule_points") or []}
    names = [k for k in SCHEDULED if any((p["gains"].get(k) or 0.0) for p in sch["points"]) or after.get(k)]
    points = []
    for p in sch["points"]:
        x = info.get(p["position_mm"], {})
        vals = {k: float(p["gains"].get(k) or 0.0) for k in names}
        pct = {k: (100.0 * (v - float(after[k])) / abs(float(after[k])) if after.get(k) else None)
               for k, v in vals.items()}
        points.append({"position_mm": p["position_mm"], "settings": vals, "vs_after_pct": pct,
                       "bw_hz": x.get("bw_hz"), "best_bw_hz": x.get("best_bw_hz"),
                       "worst_pos_gm_db": ((x.get("worst") or {}).get("position") or {}).get("gm_db"),
                       "missed": sorted((x.get("missed") or {}).keys())})
    return {"settings": names, "words": {k: SETTING_WORDS[k] for k in names},
            "units": {k: UNITS.get(k, "") for k in names}, "points": points}


def changes(before: dict, after: dict) -> list[dict]:
    """Every setting of the axis, before → after, the change in % and whether it is large."""
    out = []
    for k in SETTING_NAMES:
        if k not in before and k not in after:
            continue
        b, a = float(before.get(k) or 0.0), float(after.get(k) or 0.0)
        pct = 100.0 * (a - b) / abs(b) if b else None
        large = (pct is not None and abs(pct) >= LARGE_PCT) or (b == 0) != (a == 0)
        out.append({"setting": k, "words": SETTING_WORDS[k], "unit": UNITS.get(k, ""),
                    "before": b, "after": a, "change_pct": pct, "large": large})
    fb, fa = before.get("filters") or [], after.get("filters") or []
    if fb or fa:
        out.append({"setting": "filters", "words": "filters", "unit": "", "before": len(fb),
                    "after": len(fa), "change_pct": None, "large": fb != fa,
                    "detail": {"before": fb, "after": fa}})
    return out


def _same(a: dict | None, b: dict | None, rel: float = 1e-6) -> bool:
    if not a or not b:
        return False
    for k in SETTING_NAMES:
        x, y = float(a.get(k) or 0.0), float(b.get(k) or 0.0)
        if abs(x - y) > rel * max(abs(x), abs(y), 1e-12):
            return False
    return True


def verification(changes_of_rec: list[dict]) -> dict[str, dict]:
    """Per axis the agent's verification after apply, from its ``verified`` (passed) or
    ``rolled_back`` ("verification failed: ...") audit entry: max |measured − predicted| dB."""
    out: dict[str, dict] = {}
    for c in changes_of_rec:
        reason = c.get("reason") or ""
        if c["action"] == "verified":
            ok = True
        elif c["action"] == "rolled_back" and reason.startswith("verification failed"):
            ok = False
        else:
            continue
        for m in _VERIFIED.finditer(reason):
            err = float(m[2]) if m[2] else None
            out[m[1]] = {"ok": ok, "max_error_db": err, "at": c["at"], "utc": utc(c["at"]),
                         "reason": None if m[2] else (m[3] or "").strip()}
    return out


def _axes(r: dict) -> list[str]:
    return [a.get("axis") for a in (r.get("design") or {}).get("axes") or r["payload"].get("axes", [])]


def recommendations(recs: list[dict], changes_all: list[dict], pending: list[str],
                    current: dict[str, dict], live: bool,
                    limits: dict[str, dict] | None = None) -> list[dict]:
    """Every sent recommendation, newest first, with its place and what approving would do.

    ``pending`` and ``current`` are what the agent reports (live status, else its last status in
    the history); ``live`` says whether they are live; ``limits``: per axis the machine file's
    (for the worst case, see :func:`worst_case`).
    """
    sent = sorted((r for r in recs if r["status"] != "no_change"),
                  key=lambda r: (r.get("seq") or 0, r["created_at"]))
    by_rec: dict[str, list[dict]] = {}
    for c in changes_all:
        if c.get("rec_id"):
            by_rec.setdefault(c["rec_id"], []).append(c)
    out = []
    for i, r in enumerate(sent):
        axes = set(_axes(r))
        newer = next((n for n in sent[i + 1:] if axes & set(_axes(n))), None)
        out.append(_one(r, newer, by_rec.get(r["rec_id"], []), pending, current, live, limits or {}))
    if out:
        out[-1]["newest"] = True
    return list(reversed(out))


def _one(r: dict, newer: dict | None, log: list[dict], pending: list[str],
         current: dict[str, dict], live: bool, limits: dict[str, dict]) -> dict:
    doc = r.get("design") or {}
    status = r["status"]
    ver = verification(log)
    axes, stale = [], []
    for a in doc.get("axes") or []:
        now = current.get(a["axis"])
        is_stale = status not in DONE and now is not None and not _same(a["before"], now)
        if is_stale:
            stale.append(a["axis"])
        applied = next((c for c in log if c["action"] == "applied" and c.get("axis") == a["axis"]), None)
        axes.append({"axis": a["axis"], "changes": changes(a["before"], a["after"]),
                     "margins": margins_vs_limits(a),
                     "binding": [{"constraint": b, "words": constraint_words(
                         b, (a.get("limits") or {}).get(b))} for b in a.get("binding") or []],
                     "infeasible": [{**x, "words": constraint_words(x.get("constraint", ""),
                                                                    x.get("limit"))}
                                    for x in a.get("infeasible") or []],
                     "worst": worst_case(a, limits.get(a["axis"])), "spread": spread(a),
                     "schedule": schedule(a), "stale": is_stale, "applied_at": applied and applied["at"],
                     "verification": ver.get(a["axis"])})
    state = ("superseded" if newer is not None else "newest")
    why = _why_not(r, newer, stale, r["rec_id"] in pending, live)
    return {"rec_id": r["rec_id"], "seq": r.get("seq"), "created_at": r["created_at"],
            "created_utc": utc(r["created_at"]), "status": status, "state": state,
            "newest": False, "superseded_by": newer and {"rec_id": newer["rec_id"], "seq": newer.get("seq")},
            "pending_on_agent": r["rec_id"] in pending, "stale_axes": stale,
            "approvable": why is None, "not_approvable": why,
            "bw_hz": r.get("bw_hz"), "reason": r["payload"].get("reason", ""),
            "method": doc.get("method"), "groups": doc.get("groups") or [], "axes": axes,
            "agent": {"checks": list(AGENT_CHECKS), "log": [
                {"at": c["at"], "utc": utc(c["at"]), "action": c["action"], "axis": c.get("axis"),
                 "reason": _CLI.sub("approve it here", c.get("reason") or "")}
                for c in log if c["action"] != "applying"],
                "passed": status in ("pending", "applied") or any(c["action"] == "pending" for c in log),
                "refused": [c.get("reason") or "" for c in log if c["action"] == "refused"]},
            "verification": ver}


def _why_not(r: dict, newer: dict | None, stale: list[str], on_agent: bool, live: bool) -> str | None:
    """Why this recommendation cannot be approved (None: it can)."""
    seq = r.get("seq")
    if r["status"] in DONE:
        return f"seq {seq} was {r['status'].replace('_', ' ')} already"
    if newer is not None:
        return (f"seq {seq} is superseded by seq {newer.get('seq')} ({newer['rec_id'][:12]}): "
                "approve the newest one")
    if stale:
        return (f"seq {seq} was computed from other gains than {', '.join(stale)} "
                "have now: the agent would refuse it; capture again for a new one")
    if not on_agent:
        return (f"seq {seq} is not pending on the agent" + ("" if live else
                " (no live connection to the agent)"))
    return None


def refusal(recs: list[dict], changes_all: list[dict], rec_id: str, pending: list[str],
            current: dict[str, dict]) -> str | None:
    """Why the API refuses to forward an approval of ``rec_id`` (None: forward it).

    Only what the history knows refuses here: superseded, already done (applied, refused,
    rolled back), stale against the agent's gains. An id the history does not know goes to the
    agent, which answers for its own pending list.
    """
    for r in recommendations(recs, changes_all, pending, current, live=True):
        if r["rec_id"] == rec_id:
            if r["approvable"] or r["not_approvable"].endswith("is not pending on the agent"):
                return None
            return f"not forwarded: recommendation {rec_id[:12]} (" + r["not_approvable"] + ")"
    return None


def _verification_text(v: dict | None, applied: bool) -> str:
    if v and v.get("max_error_db") is not None:
        return (f"verified: measured within {v['max_error_db']:.2f} dB of the prediction" if v["ok"]
                else f"verification FAILED: {v['max_error_db']:.2f} dB off the prediction (rolled back)")
    if v:
        return "verification: " + (v.get("reason") or ("passed" if v["ok"] else "failed"))
    return "not verified yet (no verification by the agent)" if applied else ""


def verdict(axis: str, model: dict | None, rec: dict | None, running: dict | None = None) -> dict:
    """One line per axis for the top of the tuning view and the report: applied or not,
    verified by how much, and which constraint binds, in plain words. ``rec`` is the entry of
    :func:`recommendations` covering the axis (newest first)."""
    if model is None:
        return {"axis": axis, "state": "not identified", "text": "no model yet: capture this axis",
                "level": "note"}
    if rec is None:
        return {"axis": axis, "state": "not tuned", "level": "note",
                "text": "identified; not tuned yet (no recommendation covers it)"}
    a = next(x for x in rec["axes"] if x["axis"] == axis)
    st = rec["status"]
    run = None
    if running is not None and running["rec_id"] != rec["rec_id"]:
        ra = next(x for x in running["axes"] if x["axis"] == axis)
        run = (f"running seq {running['seq']} (applied {utc(ra.get('applied_at'))}"
               + (", " + _verification_text(ra.get("verification"), True)) + ")")
    state = {"applied": "applied", "refused": "refused by the agent", "rolled_back": "rolled back",
             "pending": "waiting for approval"}.get(st, st)
    if rec["state"] == "superseded" and st not in DONE:
        state = "superseded"
    v = a.get("verification")
    vt = _verification_text(v, st == "applied")
    bind = [b["words"] for b in a["binding"]]
    inf = [i["words"] for i in a["infeasible"]]
    parts = [f"seq {rec['seq']} {state}" + (f" {utc(a['applied_at'])}" if a.get("applied_at") else "")]
    if vt:
        parts.append(vt)
    if run:
        parts.append(run)
    parts.append("limited by " + " and ".join(bind) if bind else "no constraint binds")
    if inf:
        parts.append("could not meet " + " and ".join(inf) + " (relaxed; the agent's peak check "
                     "skips what the cloud reports infeasible)")
    level = ("bad" if (v and not v["ok"]) or st in ("refused", "rolled_back") else
             "warn" if inf or state in ("waiting for approval", "superseded") else "ok")
    return {"axis": axis, "state": state, "rec_id": rec["rec_id"], "seq": rec["seq"],
            "verified": v, "running": running and running["rec_id"], "binding": bind, "infeasible": inf, "level": level,
            "text": "; ".join(parts)}


def verdicts(store, mid: str, axes: list[str], status: dict | None = None, live: bool = False) -> list[dict]:
    """:func:`verdict` of each axis from the history (the tuning view's and the report's)."""
    listed = recommendations(store.recommendations(mid), store.changes(mid),
                             (status or {}).get("pending") or [], (status or {}).get("gains") or {}, live)
    models = store.latest_models(mid)
    out = []
    for a in axes:
        covering = [r for r in listed if any(x["axis"] == a for x in r["axes"])]
        running = next((r for r in covering if r["status"] == "applied"), None)
        out.append(verdict(a, models.get(a), covering[0] if covering else None, running))
    return out

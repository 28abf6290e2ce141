"""Trends per axis from the history: identified parameters (±1σ), settings, predicted margins,
measured verification error, and when a recommendation was applied.

    trends(store, "mcu5x") -> {"machine_id", "axes": {"X": [point, ...], ...}}

Each point: ``at`` (unix s) and ``utc``, ``kind`` ("model", "recommendation", "applied",
"verification"), the id it comes from (``model_id`` or ``rec_id``), ``values`` {name: value}
and ``stderr`` {name: 1σ} (models only; None where unknown). SI units, as the history has them.
"""

from __future__ import annotations

from machdr.shared.gains import SETTING_NAMES

from . import approval, views

MARGINS = ("vel_gm_db", "vel_pm_deg", "vel_peak_db", "vel_bw_hz", "pos_gm_db", "pos_pm_deg",
           "pos_peak_db", "pos_bw_hz")


def _point(at: float, kind: str, values: dict, stderr: dict | None = None, **ids) -> dict:
    return {"at": at, "utc": approval.utc(at), "kind": kind, **ids, "values": values,
            "stderr": stderr or {}}


def _model_point(m: dict) -> dict:
    md = m["model"] or {}
    ps = views._params(md)
    values = {p["name"]: p["value"] for p in ps}
    stderr = {p["name"]: p["stderr"] for p in ps}
    for k in ("resonance_hz", "fit_error", "coherence_mean"):
        if md.get(k) is not None:
            values[k] = md[k]
    return _point(m["created_at"], "model", values, stderr, model_id=m["model_id"])


def _predicted(pred: dict) -> dict:
    out = {}
    for loop, p in (("vel", pred.get("velocity") or {}), ("pos", pred.get("position") or {})):
        for k in ("gm_db", "pm_deg", "peak_db", "bw_hz"):
            if p.get(k) is not None:
                out[f"{loop}_{k}"] = p[k]
    tr = pred.get("tracking") or {}
    for k in ("circle_radial_um", "following_um"):
        if tr.get(k) is not None:
            out[f"tracking_{k}"] = tr[k]
    return out


def trends(store, mid: str) -> dict:
    """Every axis's series, in time order (see the module's docstring)."""
    axes: dict[str, list[dict]] = {}
    for m in store.models(mid):
        axes.setdefault(m["axis"], []).append(_model_point(m))
    changes = store.changes(mid)
    for r in store.recommendations(mid):
        if r["status"] == "no_change":
            continue
        log = [c for c in changes if c.get("rec_id") == r["rec_id"]]
        ver = approval.verification(log)
        for a in (r["design"] or {}).get("axes") or []:
            ax = a["axis"]
            after = a.get("after") or {}
            values = {k: after[k] for k in SETTING_NAMES if k in after}
            values.update(_predicted(a.get("predicted") or {}))
            axes.setdefault(ax, []).append(_point(
                r["created_at"], "recommendation", values, rec_id=r["rec_id"], seq=r.get("seq"),
                status=r["status"], binding=a.get("binding") or [],
                infeasible=[i.get("constraint") for i in a.get("infeasible") or []]))
            for c in log:
                if c["action"] == "applied" and c.get("axis") == ax:
                    g = c.get("after") or {}
                    axes[ax].append(_point(c["at"], "applied", {k: g[k] for k in SETTING_NAMES if k in g},
                                           rec_id=r["rec_id"], seq=r.get("seq")))
            v = ver.get(ax)
            if v is not None:
                axes[ax].append(_point(v["at"], "verification",
                                       {"max_error_db": v["max_error_db"]}, rec_id=r["rec_id"],
                                       seq=r.get("seq"), ok=v["ok"]))
    for pts in axes.values():
        pts.sort(key=lambda p: p["at"] or 0.0)
    return views.clean({"machine_id": mid, "axes": dict(sorted(axes.items()))})

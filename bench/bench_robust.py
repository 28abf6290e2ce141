"""Robust design (issue 18): a machine whose screws are ±30 % as stiff across the travel and whose
tables carry up to 40 % more mass, with ten times the default sensor noise and friction. Every
axis is captured at mid-travel on the simulator and identified; the nominal design (the same
machine without k_at and payload) and the robust one (with them, and robust_sigma = 2) are
evaluated on the true plant at the travel's ends and middle, empty and loaded. Printed: the
largest limit violation of each design (target robust <= 0.01 dB / 0.1 deg) and the price of
robustness in group bandwidth (target >= 90 % of the nominal). Then the scheduled design (settings
at the travel's ends and middle, each robust over the payload range there, at the group's common
bandwidth): its largest miss on the true plant at the points and halfway between, its common
bandwidth against the target "recovers at least half of the difference", and why: each point's
best bandwidth alone, and the bound, the limiting axis designed on its worst plant alone."""

from __future__ import annotations

import tempfile

from machdr.agent.capture import AxisCapture
from machdr.agent.config import AgentConfig
from machdr.cloud import engine, robust, tune
from machdr.shared import machine
from machdr.shared.model import Drive
from machdr.simulator.tnc640 import SimulatedTNC640

STIFF, LOAD, HARSH = 0.3, 0.4, 10.0
MAX_DB, MAX_DEG, BW_SHARE = 0.01, 0.1, 0.90


def varied(m, with_ranges: bool = True):
    """The machine with K(x) and payloads on its linear axes (or without: the nominal's view),
    ten times its friction and noise."""
    data = m.model_dump()
    for a in data["axes"].values():
        rz = a["realism"]
        for k in ("coulomb_friction", "position_noise_nm", "speed_noise_rad_s", "current_noise_a"):
            rz[k] *= HARSH
        if a["kind"] == "linear" and with_ranges:
            lo, hi = a["travel_mm"]
            k = a["plant"]["k"]
            a["plant"]["k_at"] = [[lo, (1 - STIFF) * k], [0.5 * (lo + hi), k], [hi, (1 + STIFF) * k]]
            a["plant"]["mt_payload_kg"] = [0.0, LOAD * a["plant"]["mt"]]
    if with_ranges:
        data["tuning"] = {**(data.get("tuning") or {}), "robust_sigma": 2.0}
    return machine.parse(data, "<bench robust>")


def identify(m) -> list:
    caps = []
    with tempfile.TemporaryDirectory() as d:
        for name in m.axes:
            with SimulatedTNC640(m, realism=True, seed=11) as sim:
                caps.append(AxisCapture(m, name, ["velocity", "position"], AgentConfig()).run(sim, d)
                            .written.capture)
        return engine.identify_captures(m, caps)


def violation(true_m, design) -> tuple[float, float, str]:
    """(dB, deg, where): the largest limit miss of the design on the true plant's cases (a
    limit the design reports infeasible for that axis, such as a rigid PI loop's velocity peak,
    is not counted: it is broken in the open)."""
    db = deg = 0.0
    where = "-"
    for a in design.axes:
        known = {i.constraint for i in a.infeasible}
        ax = true_m.axes[a.axis]
        cs = robust.cases(ax, Drive.from_axis(ax))
        w = robust.worst(cs, a.after)
        lim = tune.Constraints.from_tuning(true_m.tuning_for(a.axis))
        for loop, (gm, pm, pk) in robust.LIMIT.items():
            x = w[loop]
            misses = [(getattr(lim, gm) - (x["gm_db"] or 1e9), "db", f"{a.axis} {loop} GM"),
                      ((x["peak_db"] or -1e9) - getattr(lim, pk), "db", f"{a.axis} {loop} peak"),
                      (getattr(lim, pm) - (x["pm_deg"] or 1e9), "deg", f"{a.axis} {loop} PM")]
            names = {f"{a.axis} {loop} GM": gm, f"{a.axis} {loop} peak": pk, f"{a.axis} {loop} PM": pm}
            for v, unit, label in misses:
                if names[label] in known:
                    continue
                if unit == "db" and v > db:
                    db, where = v, f"{label} at {x['case'].get('gm_db' if 'GM' in label else 'peak_db')}"
                if unit == "deg" and v > deg:
                    deg = v
    return db, deg, where


def main() -> bool:
    base = machine.load("mcu5x")
    truth, nominal_view = varied(base), varied(base, with_ranges=False)
    models = identify(truth)
    nom = engine.tune_machine(nominal_view, models, verify=False, circle=False, structure="full")
    rob = engine.tune_machine(truth, models, verify=False, circle=False, structure="full")
    ok = True
    print(f"mcu5x with K ±{100 * STIFF:g} % over the travel, payload up to +{100 * LOAD:g} % of Mt, "
          f"{HARSH:g}x noise and friction; identified at mid-travel, empty")
    for label, d in (("nominal", nom), ("robust", rob)):
        db, deg, where = violation(truth, d)
        met = db <= MAX_DB and deg <= MAX_DEG
        ok &= met or label == "nominal"
        print(f"{label:8} group bandwidth {d.groups[0].bw_hz:.3f} Hz; largest miss on the true plant "
              f"{db:.3f} dB ({where}), {deg:.2f} deg" + ("" if label == "nominal" else
              f"  target <= {MAX_DB} dB / {MAX_DEG} deg: {'met' if met else 'MISSED'}"))
    share = rob.groups[0].bw_hz / nom.groups[0].bw_hz
    ok &= share >= BW_SHARE
    print(f"price of robustness: {100 * share:.1f} % of the nominal bandwidth (target >= "
          f"{100 * BW_SHARE:g} %: {'met' if share >= BW_SHARE else 'MISSED'})")
    sch = engine.tune_machine(truth, models, verify=False, circle=False, structure="full", schedule=True)
    db = scheduled_violation(truth, sch)
    met = db <= MAX_DB
    ok &= met
    print(f"scheduled: largest miss on the true plant (points, halfway between, payload ends and "
          f"middle) {db:.3f} dB  target <= {MAX_DB} dB: {'met' if met else 'MISSED'}")
    bn, br = nom.groups[0].bw_hz, rob.groups[0].bw_hz
    common = min(min(p["best_bw_hz"] for p in a.schedule_points) if a.schedule else
                 a.predicted["position"].bw_hz for a in sch.axes if a.axis in sch.groups[0].axes)
    common = max(common, br)          # the unscheduled settings hold at every point at br
    rec = (common - br) / (bn - br)
    ok &= rec >= 0.5
    print(f"scheduled common bandwidth {common:.3f} Hz: recovers {100 * rec:.0f} % of the "
          f"{bn - br:.3f} Hz difference (target >= 50 %: {'met' if rec >= 0.5 else 'MISSED'})")
    lim_ax = rob.groups[0].limited_by
    a = next(x for x in sch.axes if x.axis == lim_ax)
    for p in a.schedule_points:
        print(f"  {lim_ax} point {p['position_mm']:+g} mm: best alone {p['best_bw_hz']:.3f} Hz "
              f"({100 * (p['best_bw_hz'] - br) / (bn - br):+.0f} % of the difference), runs "
              f"{p['bw_hz']:.3f} Hz")
    (worst_plant, worst_notch), (nom_plain, nom_notch) = (worst_alone(truth, models, lim_ax, w)
                                                          for w in (True, False))
    print(f"  bound: {lim_ax} designed on its worst plant alone (soft end, full payload, no "
          f"robustness) reaches {worst_plant:.3f} Hz = {100 * worst_plant / bn:.1f} % of the nominal; "
          "a common bandwidth cannot exceed it, scheduled or not")
    print(f"  with a notch at the table mode (the best of {len(engine.NOTCH_TRIES)} tried) on both: worst "
          f"plant {worst_notch:.3f} Hz, nominal plant {nom_notch:.3f} Hz (without: {nom_plain:.3f}): "
          f"{100 * worst_notch / nom_notch:.1f} % — the bound scales with the table mode, filters or not")
    return ok


def scheduled_violation(true_m, design) -> float:
    """The largest limit miss (dB or deg, whichever is larger in its unit's target ratio) of the
    scheduled settings on the true plant at each point, halfway between, empty/half/full."""
    worst = 0.0
    for a in design.axes:
        if a.schedule is None:
            continue
        ax = true_m.axes[a.axis]
        lim = tune.Constraints.from_tuning(true_m.tuning_for(a.axis))
        known = {i.constraint for i in a.infeasible}
        xs = a.schedule.positions_mm
        lo, hi = ax.plant.mt_payload_kg or (0.0, 0.0)
        for x in xs + [0.5 * (u + v) for u, v in zip(xs, xs[1:])]:
            cs = [robust.Case("t", Drive.from_axis(ax.at(x * 1e-3, m))) for m in (lo, 0.5 * (lo + hi), hi)]
            miss = robust.deficits(robust.worst(cs, a.schedule.at(x * 1e-3)), lim)
            for n, v in miss.items():
                if n not in known:
                    worst = max(worst, v if not n.endswith("pm_deg") else v * MAX_DB / MAX_DEG)
    return worst


def worst_alone(true_m, models, name: str, worst: bool = True) -> tuple[float, float]:
    """(without filters, with the best notch at its table mode): the axis's best bandwidth
    designed on its identified model carried to the soft end with the full payload (``worst``;
    else the nominal model as identified), one plant, no robustness asked."""
    import dataclasses
    from machdr.cloud import feedforward as ff
    from machdr.cloud.identification import Known
    from machdr.shared.gains import Notch
    from machdr.shared.schedule import drive_at
    ax = true_m.axes[name]
    am = next(m for m in models if m.axis == name)
    d = am.axis_model(Known.from_axis(ax)).drive()
    if worst:
        soft = min(ax.travel_mm, key=lambda x: ax.plant.k_at_m(x * 1e-3))
        d = drive_at(d, ax, soft * 1e-3, max(ax.plant.mt_payload_kg or (0.0, 0.0)))
    t = true_m.tuning_for(name)
    box, lim = tune.Box.of(ax, t), tune.Constraints.from_tuning(t)
    plain = tune.tune_axis(d, box, lim).best().bw_hz
    fr = ff.table_mode_hz(d)
    notched = [tune.tune_axis(d, dataclasses.replace(box, filters=(Notch(
        freq_hz=fr, bandwidth_hz=width * fr, depth_db=depth),)), lim).best().bw_hz
        for width, depth in engine.NOTCH_TRIES]
    return plain, max(notched)

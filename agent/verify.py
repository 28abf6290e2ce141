"""After-apply verification: the closed position loop and the tracking, measured against the prediction.

The recommendation carries the model its settings were computed from. Two runs per axis:
the position-loop chirp (feedforward off, as every capture's position loop), whose FRF must match
the model's closed loop (|Δ| in dB where coherence is high, up to ten times the predicted
bandwidth); and a tracking run, the circle test's sine on this axis with its feedforward running,
whose following error at ω = v/R must match the predicted R·|1 − T(jω)|. A mismatch means the
model (or the feedforward built on it) is wrong for this machine, so the caller rolls back.
"""

from __future__ import annotations

import math

import numpy as np

from machdr.shared import circle as circ
from machdr.shared import frf, model
from machdr.shared.gains import Gains
from machdr.shared.recommendation import Recommendation

from .prediction import predict_series
from .safety import Envelope

from . import capture as cap
from .spool import Spool


def compare(rec_axis, recording, start: float, tol_db: float, min_coherence: float = 0.9,
            f0_hz: float = 1.0, f1_hz: float | None = None, gains: Gains | None = None,
            drive=None) -> dict:
    """Max |measured − predicted| (dB) of x/x_ref over the trusted band of one axis.

    The band: the identification's fit band of the sweep (:func:`machdr.shared.frf.fit_band_hz`),
    up to 10× the predicted bandwidth — below it the closed loop is ~1 whatever the plant, above
    it the velocity loop and the table mode show, which is where a wrong model differs. The FRF is
    the unwindowed sweep estimate, as there. ``gains``: what the loop ran with (default the
    recommended settings); ``drive``: the plant it ran on (default the recommendation's model).
    """
    fs = recording.sample_rate_hz
    lo, top = frf.fit_band_hz(f0_hz, f1_hz, fs)
    hi = min(10 * model_bw(rec_axis), top)
    f = np.geomspace(lo, max(hi, 2 * lo), 80)
    est = frf.sweep_h1(recording.command, np.asarray(recording.position) - start, fs, f)
    ok = est.coherence >= min_coherence
    if ok.sum() < 5:
        return {"axis": rec_axis.axis, "ok": False, "max_error_db": None,
                "reason": f"only {int(ok.sum())} points with coherence >= {min_coherence}"}
    g = rec_axis.after if gains is None else gains
    h = model.tracking(rec_axis.model.drive() if drive is None else drive, g,
                       2 * math.pi * est.freq_hz[ok])
    err = np.abs(20 * np.log10(np.abs(est.h[ok]) / np.abs(h)))
    worst = float(np.max(err))
    return {"axis": rec_axis.axis, "ok": worst <= tol_db, "max_error_db": worst,
            "points": int(ok.sum()), "band_hz": [float(est.freq_hz[ok][0]), float(est.freq_hz[ok][-1])]}


def plant_at(machine, rec_axis, position: float):
    """The recommendation's model with the table at ``position`` (m or rad), where the
    verification runs: carried from where the model was identified (K from the machine file's
    k_at, as the design; the payload it carried then kept), else the model as it is."""
    m = rec_axis.model
    ax = machine.axis(rec_axis.axis)
    if m.kind != "linear" or not (ax.plant.k_at and ax.travel_mm):
        return m.drive()
    return m.drive_at(ax, position, m.payload_kg)


def model_bw(rec_axis) -> float:
    bw = rec_axis.predicted["position"].bw_hz if "position" in rec_axis.predicted else None
    return float(bw) if bw else 10.0


def verify_applied(driver, machine, cfg, rec: Recommendation, out_dir, machine_id: str,
                   spool: Spool | None = None) -> dict:
    """Capture each applied axis's position loop and compare; runs on the driver's thread.

    Each capture is compared as recorded (the file is not read back) and spooled for the cloud
    as soon as it is written when ``spool`` is given.
    """
    d = cfg.daemon
    results, files = [], []
    for ra in rec.axes:
        job = cap.AxisCapture(machine, ra.axis, ["position"], cfg, machine_id=machine_id,
                              duration_s=d.verify_duration_s,
                              driver_name=getattr(driver, "name", "driver"), spool=spool)
        res = job.run(driver, out_dir)
        files.append(str(res.path))
        if res.aborted:
            results.append({"axis": ra.axis, "ok": False, "reason": f"capture aborted: {res.reason}"})
            continue
        c = res.written.capture
        ex = c.meta.excitation["position"]
        r = compare(ra, c.recordings["position"], c.meta.start_position, d.verify_tolerance_db,
                    f0_hz=ex.f0_hz, f1_hz=ex.f1_hz, gains=ex.gains or c.meta.gains,
                    drive=plant_at(machine, ra, c.meta.start_position))
        if d.verify_tracking:
            r["tracking"] = tracking_run(driver, machine, cfg, ra)
            r["ok"] = r["ok"] and r["tracking"]["ok"]
        results.append(r)
    ok = all(r["ok"] for r in results)
    summary = "; ".join(f"{r['axis']}: " + _axis_text(r) for r in results)
    return {"ok": ok, "axes": results, "files": files,
            "summary": ("measured matches prediction: " if ok else "MISMATCH: ") + summary}


def _axis_text(r: dict) -> str:
    frf_text = (f"max {r['max_error_db']:.2f} dB" if r.get("max_error_db") is not None
                else r.get("reason", ""))
    t = r.get("tracking")
    if not t:
        return frf_text
    if t.get("following_um") is None:
        return f"{frf_text}, tracking {t.get('reason', 'not run')}"
    return (f"{frf_text}, following {t['following_um']['measured']:.1f} {t['unit']} measured vs "
            f"{t['following_um']['predicted']:.1f} predicted")


# --- the tracking run ------------------------------------------------------------------------------

SETTLE_PERIODS = 1      # the start's transient dies within one revolution at these bandwidths


def circle_test(rec_axis) -> circ.CircleTest:
    """The circle test the recommendation predicted its tracking for (else the default)."""
    t = (rec_axis.predicted or {}).get("tracking")
    mm, feed = getattr(t, "radius_mm", None), getattr(t, "feed_mm_min", None)
    if mm and feed:
        return circ.CircleTest(radius_m=mm / 1e3, feed_m_s=feed / 6e4)
    return circ.DEFAULT_TEST


def tracking_amplitude(env: Envelope, unit_pred: dict, radius: float, start: float,
                       fe_fraction: float = 0.5, current_fraction: float = 0.8) -> tuple[float, float]:
    """(amplitude, direction ±1) of the run x_ref = ±A·(cos ωt − 1): the circle's radius, or
    less where the travel left on the roomier side, the following-error limit or the predicted
    current limit (``unit_pred``: the linear model's series at A = 1) bind."""
    room_lo, room_hi = start - env.travel_lo, env.travel_hi - start
    sign = -1.0 if room_lo >= room_hi else 1.0
    caps = [radius, 0.45 * max(room_lo, room_hi)]
    fe, cur = (float(np.max(np.abs(unit_pred[k]))) for k in ("following_error", "current_a"))
    if fe > 0:
        caps.append(fe_fraction * env.following_error / fe)
    if cur > 0:
        caps.append(current_fraction * env.predicted_current_a / cur)
    return max(min(caps), 0.0), sign


def tracking_run(driver, machine, cfg, rec_axis) -> dict:
    """Run the circle test's sine on one axis with its settings as applied; its tracking
    response at ω (a least-squares sine fit over whole revolutions after one to settle) against
    the model's: following error A·|1 − T| and radial error A·||T| − 1|, with A the run's
    amplitude (the circle's radius unless the envelope is tighter)."""
    d, name = cfg.daemon, rec_axis.axis
    ax = machine.axis(name)
    fs = float(machine.machine.sample_rate_hz)
    test = circle_test(rec_axis)
    w = circ.omega_rad_s(test.radius_m, test.feed_m_s)
    periods = SETTLE_PERIODS + d.verify_tracking_periods
    n = int(round(periods * 2 * math.pi / w * fs))
    shape = np.cos(w * np.arange(n) / fs) - 1.0
    gains = driver.read_gains(name)
    start = driver.read_state(name).position
    env = Envelope.of(name, ax, cfg.limits, start)
    amp, sign = tracking_amplitude(env, predict_series(ax, gains, "position", shape, fs),
                                   test.radius_m, start)
    scale, unit = (1e6, "um") if ax.kind == "linear" else (1e6, "urad")
    base = {"axis": name, "radius_mm": test.radius_m * 1e3, "feed_mm_min": test.feed_m_s * 6e4,
            "freq_hz": w / (2 * math.pi), "unit": unit}
    if amp < 0.1 * test.radius_m:
        return {**base, "ok": True, "amplitude": amp,
                "reason": f"skipped: the envelope allows only {amp * scale:.0f} {unit}"}
    cmd = sign * amp * shape
    rec = driver.excite(name, "position", cmd, check=env.check_block, block=cfg.excitation.block)
    if rec.aborted or len(rec) < n:
        cap._rest(driver, name)
        return {**base, "ok": False, "amplitude": amp,
                "reason": f"tracking run aborted: {rec.reason or 'stopped early'}"}
    i0 = int(round(SETTLE_PERIODS * 2 * math.pi / w * fs))
    pos = np.asarray(rec.position, float)[i0:n] - start
    t_meas = frf.sine_ratio(cmd[i0:n], pos, w, fs)
    t_pred = complex(model.tracking(plant_at(machine, rec_axis, start), gains, np.array([w]))[0])
    return {**base, **tracking_verdict(t_meas, t_pred, amp, d.verify_tracking_tolerance,
                                       d.verify_tracking_floor_um * 1e-6, scale)}


def tracking_verdict(t_meas: complex, t_pred: complex, amplitude: float, tol: float,
                     floor: float, scale: float = 1e6) -> dict:
    """Measured against predicted following error: the phasors A·(1 − T) may differ by at most
    ``tol`` of the predicted amplitude plus ``floor`` (m or rad) — in phase too, which is where
    a wrong inertia under an acceleration feedforward shows; the amplitudes A·|1 − T| and the
    radial errors A·||T| − 1| are reported."""
    follow = {"measured": amplitude * abs(1 - t_meas), "predicted": amplitude * abs(1 - t_pred)}
    radial = {"measured": amplitude * abs(abs(t_meas) - 1), "predicted": amplitude * abs(abs(t_pred) - 1)}
    diff = amplitude * abs(t_meas - t_pred)
    ok = diff <= tol * follow["predicted"] + floor
    return {"ok": bool(ok), "amplitude": amplitude, "difference_um": diff * scale,
            "following_um": {k: v * scale for k, v in follow.items()},
            "radial_um": {k: v * scale for k, v in radial.items()},
            "phase_deg": {"measured": math.degrees(np.angle(t_meas)),
                          "predicted": math.degrees(np.angle(t_pred))}}

"""After-apply verification: re-capture the closed position loop, compare with the prediction.

The recommendation carries the model its gains were computed from; the measured closed-loop FRF
at the new gains must match that model's prediction (|Δ| in dB, where coherence is high, up to
ten times the predicted bandwidth). A mismatch means the model was wrong for this machine, so the
caller rolls the gains back.
"""

from __future__ import annotations

import math

import numpy as np

from machdr.shared import frf, model
from machdr.shared.recommendation import Recommendation

from . import capture as cap
from .spool import Spool


def compare(rec_axis, recording, start: float, tol_db: float, min_coherence: float = 0.9,
            f0_hz: float = 1.0, f1_hz: float | None = None) -> dict:
    """Max |measured − predicted| (dB) of x/x_ref over the trusted band of one axis.

    The band: the identification's fit band of the sweep (:func:`machdr.shared.frf.fit_band_hz`),
    up to 10× the predicted bandwidth — below it the closed loop is ~1 whatever the plant, above
    it the velocity loop and the table mode show, which is where a wrong model differs. The FRF is
    the unwindowed sweep estimate, as there.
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
    h = model.tracking(rec_axis.model.drive(), rec_axis.after, 2 * math.pi * est.freq_hz[ok])
    err = np.abs(20 * np.log10(np.abs(est.h[ok]) / np.abs(h)))
    worst = float(np.max(err))
    return {"axis": rec_axis.axis, "ok": worst <= tol_db, "max_error_db": worst,
            "points": int(ok.sum()), "band_hz": [float(est.freq_hz[ok][0]), float(est.freq_hz[ok][-1])]}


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
        results.append(compare(ra, c.recordings["position"], c.meta.start_position,
                               d.verify_tolerance_db, f0_hz=ex.f0_hz, f1_hz=ex.f1_hz))
    ok = all(r["ok"] for r in results)
    summary = "; ".join(f"{r['axis']}: " + (f"max {r['max_error_db']:.2f} dB" if r.get("max_error_db")
                                             is not None else r.get("reason", "")) for r in results)
    return {"ok": ok, "axes": results, "files": files,
            "summary": ("measured matches prediction: " if ok else "MISMATCH: ") + summary}

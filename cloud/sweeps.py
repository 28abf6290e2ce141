"""A recorded sweep as data for identification: checks that refuse garbage, and its FRF.

A recording that was aborted, is too short, holds NaN, is constant, saturated the current or is
clipped never becomes an FRF; the FRF is H1 of the unwindowed sweep on the fit band
(``docs/identification.md``).
"""

from __future__ import annotations

import numpy as np

from machdr.shared.driver import Recording
from machdr.shared.errors import ModelError
from machdr.shared.frf import FRF, fit_band_hz, sweep_h1


class IdentificationRefused(ModelError):
    """The data cannot give a trustworthy model (NaN, clipped, no coherence, no fit...)."""

    hint = "re-record the capture (check amplitude, limits and that the axis moved freely)"



def _clipped(x: np.ndarray) -> bool:
    """True when the series sits on its extreme values for long (a saturated, flat-topped signal).

    A coarsely quantised signal (few distinct levels) also dwells on its extremes, so only series
    with many levels are judged: clipped when >= 5 % of the samples equal the max or the min.
    """
    if np.unique(x[:: max(x.size // 20000, 1)]).size < 64:
        return False
    at = (x >= x.max()) | (x <= x.min())
    return bool(np.mean(at) >= 0.05)


def check_recording(rec: Recording, current_limit_a: float | None = None) -> None:
    """Raise IdentificationRefused if the recording cannot give an FRF."""
    what = f"{rec.axis} {rec.loop} loop"
    if rec.aborted:
        raise IdentificationRefused(f"{what}: the excitation was aborted ({rec.reason or 'no reason'})")
    out = rec.speed_rad_s if rec.loop == "velocity" else rec.position
    if rec.command.size < 1024 or out.size != rec.command.size:
        raise IdentificationRefused(f"{what}: {rec.command.size} samples is too short or the "
                                    "series have different lengths")
    for name, x in (("command", rec.command), ("output", out), ("current", rec.current_a)):
        if not np.all(np.isfinite(x)):
            raise IdentificationRefused(f"{what}: the {name} series contains NaN or inf")
    if np.ptp(rec.command) == 0 or np.ptp(out) == 0:
        raise IdentificationRefused(f"{what}: the command or the response is constant")
    if current_limit_a is not None and rec.current_a.size:
        sat = np.mean(np.abs(rec.current_a) >= 0.995 * current_limit_a)
        if sat > 1e-3:
            raise IdentificationRefused(
                f"{what}: the current sat at its {current_limit_a:g} A limit for {100 * sat:.1f} % "
                "of the samples (the drive was not linear)", hint="re-record with a smaller amplitude")
    for name, x in (("command", rec.command), ("response", out)):
        if _clipped(x):
            raise IdentificationRefused(f"{what}: the {name} is clipped (flat tops)",
                                        hint="re-record with a smaller amplitude")


def frf_of(rec: Recording, f0_hz: float = 1.0, f1_hz: float | None = None, points: int = 160,
           current_limit_a: float | None = None, periods: int = 1) -> FRF:
    """FRF of one recording: θ'/ω_cmd (velocity loop) or x/x_ref (position loop).

    H1 = S_uy/S_uu with coherence, from the unwindowed sweep spectra summed over log-spaced
    bands (:func:`machdr.shared.frf.sweep_h1`), on the fit band of the sweep.
    """
    check_recording(rec, current_limit_a)
    fs = rec.sample_rate_hz
    out = rec.speed_rad_s if rec.loop == "velocity" else rec.position
    lo, hi = fit_band_hz(f0_hz, f1_hz, fs)
    if not hi > lo:
        raise IdentificationRefused(f"{rec.axis} {rec.loop} loop: the sweep {f0_hz:g}-"
                                    f"{f1_hz or 0.4 * fs:g} Hz leaves no band to fit")
    periods = max(int(periods), 1) if rec.command.size % max(int(periods), 1) == 0 else 1
    return sweep_h1(rec.command, out, fs, np.geomspace(lo, hi, points), periods)
